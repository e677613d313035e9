"""Test configuration: float64 available everywhere (float32 is tested with explicit dtypes), and
one persistent XLA compilation cache for the whole run, every program however fast it compiles,
so the workers, the notebook kernels and the subprocesses that compile the same programs compile
them once, and a second run compiles none. The suite keeps its own cache (:mod:`jaxvs.cache`):
``$JAXVS_CACHE_DIR`` defaults here to ``jaxvs-test-cache`` in the system's temporary directory,
so its every-program compile cache stays out of the user's ``~/.cache/jaxvs``."""

import os
import tempfile

os.environ.setdefault("JAXVS_CACHE_DIR", os.path.join(tempfile.gettempdir(), "jaxvs-test-cache"))
# Every program, however fast it compiles: the suite's thousands of small programs are most of
# its compile time, and a second run then compiles none of them (programs with host callbacks,
# the rendered loop's, are never cached). Read by jax at import, left as set by
# jaxvs.cache.enable_compilation_cache (experiments call it in-process).
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# The same cache for every subprocess a test starts (episodes on several devices, benchmarks,
# notebook kernels, servers): they inherit this environment.
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(os.environ["JAXVS_CACHE_DIR"], "xla")
)

import jax  # noqa: E402

from jaxvs.cache import enable_compilation_cache  # noqa: E402

jax.config.update("jax_enable_x64", True)
enable_compilation_cache()


import gc  # noqa: E402
import sys  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def _release_each_modules_programs():
    """After each test module, drop its compiled programs and render contexts: a worker runs
    dozens of modules, and programs kept from all of them take several GB (a program another
    module needs again comes back from the persistent cache)."""
    yield
    loop = sys.modules.get("keypoint_net.closed_loop")
    if loop is not None:
        loop.close_pools()
    jax.clear_caches()
    gc.collect()
