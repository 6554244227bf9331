import pytest
from datahelpers import tiny_collect, world_cfg

from retnav.data.collect import collect


@pytest.fixture(scope="session")
def shard_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    collect(world_cfg("open_sky", 0), tiny_collect(num_eyes=2), str(out), 0)
    return out
