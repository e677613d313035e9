"""Test configuration: float64 available everywhere; float32 is tested with explicit dtypes."""

import jax

jax.config.update("jax_enable_x64", True)
