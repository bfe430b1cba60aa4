"""Settings every test process (and every process a test starts) shares: the OpenMP
defaults of gspl's processes that share cores (tests run beside each other), set before
torch loads, and a precision-choice cache of this test session's own, so that tests
neither read nor write the user's cache.

Tests marked ``slow`` start real processes (a cluster, a router, service subprocesses)
that load both cores; under pytest-xdist (``make test`` runs ``-n 2 --dist loadgroup``)
they share one group, so they run one at a time; the other tests go to whichever worker
is free.
"""

import atexit
import os
import shutil
import tempfile

import pytest

from common.thread_plan import apply_openmp_defaults

apply_openmp_defaults()
CACHE = tempfile.mkdtemp(prefix="gspl-test-cache-")
os.environ["GSPL_CACHE_DIR"] = CACHE
atexit.register(shutil.rmtree, CACHE, ignore_errors=True)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker("slow"):
            item.add_marker(pytest.mark.xdist_group("real-processes"))
