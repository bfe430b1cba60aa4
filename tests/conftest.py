"""Settings every test process (and every process a test starts) shares: gspl's OpenMP
defaults before torch loads, and a precision-choice cache of this test session's own, so
that tests neither read nor write the user's cache.

Tests marked ``slow`` start real processes (a cluster, a router, service subprocesses)
that load both cores; under pytest-xdist (``make test`` runs ``-n 2 --dist loadgroup``)
they share one group, so they run one at a time while the other worker takes the rest.
"""

import os
import tempfile

import pytest

from common.thread_plan import apply_openmp_defaults

apply_openmp_defaults()
os.environ.setdefault("GSPL_CACHE_DIR", tempfile.mkdtemp(prefix="gspl-test-cache-"))


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker("slow"):
            item.add_marker(pytest.mark.xdist_group("real-processes"))
