"""Specification of jaxvs.xla_options: compiler options for jaxvs's programs."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import X_O, K

from jaxvs import detector, servo, trials, worlds, xla_options


def test_cpu_backend_gets_the_documented_options_and_others_get_xla_defaults():
    assert xla_options.compiler_options("cpu") == {
        "xla_cpu_experimental_ynn_fusion_type": "",
        "xla_cpu_multi_thread_eigen": False,
        "xla_cpu_use_fusion_emitters": False,
    }
    assert xla_options.compiler_options("gpu") is None
    assert xla_options.compiler_options("tpu") is None
    assert xla_options.compiler_options() == xla_options.compiler_options(jax.default_backend())


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="XLA:CPU's options")
def test_xla_knows_every_option_and_its_value():
    # An option XLA does not know, or a value of the wrong type, fails the compile.
    x = jnp.arange(3.0)
    opts = xla_options.compiler_options("cpu")
    compiled = jax.jit(lambda a: a + 1).lower(x).compile(compiler_options=opts)
    np.testing.assert_array_equal(compiled(x), x + 1)


def test_options_are_a_fresh_dict_each_call():
    a = xla_options.compiler_options("cpu")
    a["xla_cpu_multi_thread_eigen"] = True
    assert xla_options.CPU_OPTIONS["xla_cpu_multi_thread_eigen"] is False


@pytest.mark.slow
def test_episodes_compiled_with_the_options_equal_the_defaults_to_rounding():
    X_o = jnp.asarray(X_O, jnp.float32)
    Kj = jnp.asarray(K, jnp.float32)
    tr = trials.sample_batch(jax.random.PRNGKey(0), 4, X_o, Kj)
    world = worlds.free_camera()
    ctrl = servo.make_controller("ekf", X_o, Kj, 1 / 30)
    cfg = servo.EpisodeConfig(steps=20)
    noise = detector.SyntheticNoise(sigma_px=1.0)

    def run(key, tr):
        det = lambda k, T: detector.synthetic(k, T, X_o, Kj, noise)  # noqa: E731
        return servo.run(key, tr, world, det, ctrl, cfg).T_co

    key = jax.random.PRNGKey(1)
    opts = xla_options.compiler_options()
    tuned = jax.jit(run, compiler_options=opts)(key, tr)
    plain = jax.jit(run)(key, tr)
    np.testing.assert_allclose(np.asarray(tuned), np.asarray(plain), atol=1e-4)
    assert np.isfinite(np.asarray(tuned)).all()


_SYNC_SCRIPT = """
import jax, jax.numpy as jnp
from jaxvs import xla_options
xla_options.sync_dispatch()
assert jax.config.values["jax_cpu_enable_async_dispatch"] is False
from jaxvs import so3
w = so3.log(jax.jit(so3.exp)(jnp.array([0.1, -0.2, 0.3])))
assert abs(float(w[2]) - 0.3) < 1e-5
xla_options.sync_dispatch()  # the setting in force: a no-op
try:
    xla_options.sync_dispatch(False)
except RuntimeError as err:
    assert "before JAX's first computation" in str(err)
else:
    raise AssertionError("switching back after the first computation did not raise")
print("ok")
"""


def test_sync_dispatch_applies_before_the_first_computation_and_refuses_after():
    r = subprocess.run([sys.executable, "-c", _SYNC_SCRIPT], capture_output=True, text=True,
                       timeout=120)  # fmt: skip
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]


_CACHE_SCRIPT = """
import jax
from jaxvs.cache import enable_compilation_cache
enable_compilation_cache()
print(jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
"""


@pytest.mark.parametrize("min_s, expected", [(None, "1.0"), ("0", "0.0")])
def test_the_compilation_cache_keeps_jaxs_own_minimum_compile_time_if_set(
    tmp_path, min_s, expected
):
    env = {k: v for k, v in os.environ.items() if k != "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"}
    env["JAXVS_CACHE_DIR"] = str(tmp_path)
    if min_s is not None:
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = min_s
    r = subprocess.run([sys.executable, "-c", _CACHE_SCRIPT], env=env, capture_output=True,
                       text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == [str(tmp_path / "xla"), expected]
