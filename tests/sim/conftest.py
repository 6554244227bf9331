import pytest
from simhelpers import make_world

from retnav.sim.world import World


@pytest.fixture(scope="session")
def open_world() -> World:
    return make_world("open_sky")


@pytest.fixture(scope="session")
def intact_world() -> World:
    return make_world("intact")


@pytest.fixture(params=["open_sky", "intact"], scope="session")
def any_world(request, open_world, intact_world) -> World:
    return open_world if request.param == "open_sky" else intact_world
