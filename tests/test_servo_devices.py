"""Episodes on several XLA CPU devices: a batch split over two devices finishes (no deadlock of
batched LAPACK calls in XLA's shared CPU pool) and matches one device. Its own file, so that the
suite's workers (``--dist loadfile``) run this long test beside the rest of the servo tests."""

import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow

_TWO_DEVICES = """
import jax
jax.config.update("jax_num_cpu_devices", 2)
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxvs import detector, objects, servo, trials, worlds, xla_options

X_o = np.asarray(objects.get("gear").keypoints, np.float32)
K = np.asarray([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]], np.float32)
tr = trials.sample_batch(jax.random.PRNGKey(0), 1024, X_o, K)  # enough for both devices' LAPACK calls to overlap
cfg = servo.EpisodeConfig(steps=10)
split = jax.device_put(tr, NamedSharding(Mesh(np.array(jax.devices()), ("t",)), PartitionSpec("t")))
for method in ("ekf", "ibvs"):
    ctrl = servo.make_controller(method, X_o, K, cfg.dt, gain=1.0)
    det = lambda k, T: detector.synthetic(k, T, X_o, K, detector.SyntheticNoise(sigma_px=1.0))
    run = jax.jit(lambda key, t: servo.run(key, t, worlds.free_camera(), det, ctrl, cfg),
                  compiler_options=xla_options.compiler_options())
    one = run(jax.random.PRNGKey(1), tr)
    two = run(jax.random.PRNGKey(1), split)
    assert len(two.T_co.sharding.device_set) == 2, two.T_co.sharding
    d = float(np.abs(np.asarray(one.T_co) - np.asarray(two.T_co)).max())
    assert d < 1e-3, (method, d)
    print(method, "ok", d)
"""


def test_episodes_split_over_two_cpu_devices_finish_and_match_one_device():
    # Two devices running batched LAPACK calls (PnP's starts, IBVS's SVD) at once could deadlock
    # XLA's shared CPU pool; with several CPU devices those calls go one matrix at a time.
    try:
        r = subprocess.run(
            [sys.executable, "-c", _TWO_DEVICES],
            capture_output=True,
            text=True,
            timeout=240,
        )
    except subprocess.TimeoutExpired:
        pytest.fail("episodes on two CPU devices hung (batched LAPACK calls on both devices)")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "ekf ok" in r.stdout and "ibvs ok" in r.stdout
