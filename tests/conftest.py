"""Settings every test process (and every process a test starts) shares: gspl's OpenMP
defaults before torch loads, and a precision-choice cache of this test session's own, so
that tests neither read nor write the user's cache."""

import os
import tempfile

from common.thread_plan import apply_openmp_defaults

apply_openmp_defaults()
os.environ.setdefault("GSPL_CACHE_DIR", tempfile.mkdtemp(prefix="gspl-test-cache-"))
