import os

import pytest

# Tests measure behaviour, not speed: keep BLAS/torch to one thread so parallel helpers and
# the two cores of CI are not oversubscribed.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Under ``pytest -n N --dist loadgroup`` (make test), keep each file on one worker, so
    that its module- and session-scoped fixtures are built once, unless the file is marked
    ``spread`` (function-scoped fixtures only): those tests go to whichever worker is free."""
    for item in items:
        if item.get_closest_marker("spread") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
