"""Test configuration: float64 available everywhere (float32 is tested with explicit dtypes), and
one persistent XLA compilation cache for the whole run, so the workers, the notebook kernels and
the subprocesses that compile the same programs compile them once. ``$JAXVS_CACHE`` (default: a
folder in the system's temporary directory) names it, as for ``jaxvs evaluate``."""

import os
import tempfile

os.environ.setdefault("JAXVS_CACHE", os.path.join(tempfile.gettempdir(), "jaxvs-test-xla-cache"))

import jax  # noqa: E402

from jaxvs.cli import enable_compilation_cache  # noqa: E402

jax.config.update("jax_enable_x64", True)
enable_compilation_cache()
