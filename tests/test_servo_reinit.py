"""Specification of EKF-PBVS's lockout recovery (``servo.ekf_controller(reinit_after=...)``).

A locked-out filter is confidently wrong: its gate rejects every correct keypoint, and without
recovery it servos on its prediction alone. The controller steps here on a still camera (the
same true pose every frame, exact keypoints, a zero motion prior), so only the filter moves.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import X_O, K, pose, rot

from jaxvs import camera, detector, ekf, servo

F32 = np.float32
X32 = jnp.asarray(X_O, F32)
K32 = jnp.asarray(K, F32)
DT = 1.0 / 30.0
T_CO = jnp.asarray(pose(rot([0.2, -0.1, 0.05]), [0.01, -0.02, 0.2]), F32)
T_CDO = jnp.asarray(pose(np.eye(3), [0.0, 0.0, 0.15]), F32)
STEPS = 8


def frame(mask=None):
    uv = jax.vmap(lambda X: camera.project(K32, T_CO[:3, :3] @ X + T_CO[:3, 3]))(X32)
    Q = jnp.broadcast_to(0.25 * jnp.eye(2, dtype=F32), (len(X_O), 2, 2))
    return detector.Measurement.create(uv, Q, mask)


def start(offset_m):
    """The controller's state with the filter ``offset_m`` off along x and confident (1 mm)."""
    T = T_CO.at[0, 3].add(offset_m)
    P = jnp.diag(jnp.array([1e-6] * 3 + [1e-5] * 3, F32))
    return servo.EKFControllerState(
        filter=ekf.init(T, P), v_prev=jnp.zeros(6, F32), T_cdo=T_CDO, initialised=jnp.array(True)
    )


@functools.cache
def run(offset_m, reinit_after=None, n_seen=9):
    """``STEPS`` steps on the same frame: (filter x error per step (m), n_used, bad_frames, v)."""
    c = servo.ekf_controller(X32, K32, DT, gate=0.99, reinit_after=reinit_after)
    meas = frame(jnp.arange(len(X_O)) < n_seen)

    def body(cs, _):
        cs, v, extras = c.step(cs, meas)
        cs = dataclasses.replace(cs, v_prev=jnp.zeros_like(cs.v_prev))  # the camera stays
        return cs, (cs.filter.t[0] - T_CO[0, 3], extras.n_used, cs.bad_frames, v)

    _, out = jax.jit(lambda s: jax.lax.scan(body, s, None, length=STEPS))(start(offset_m))
    return jax.device_get(out)


@pytest.mark.slow
def test_without_recovery_a_locked_out_filter_stays_off_and_uses_no_keypoint():
    err, n_used, bad, _ = run(0.08)
    assert np.all(n_used == 0)
    assert np.all(np.abs(err) > 0.05)
    np.testing.assert_array_equal(bad, 0)  # not counted without reinit_after


@pytest.mark.slow
def test_recovery_restarts_the_filter_at_the_pnp_pose_after_reinit_after_frames():
    err, n_used, bad, _ = run(0.08, reinit_after=3)
    assert np.all(np.abs(err[:2]) > 0.05)  # two locked frames: still off
    np.testing.assert_array_equal(bad[:2], [1, 2])
    assert abs(err[2]) < 2e-3 and bad[2] == 0  # the third: started again from this frame's PnP
    assert np.all(np.abs(err[2:]) < 2e-3)
    assert np.all(n_used[3:] == len(X_O))  # tracking again


@pytest.mark.slow
def test_too_few_keypoints_in_view_is_not_a_lockout():
    err, n_used, bad, _ = run(0.08, reinit_after=1, n_seen=3)
    np.testing.assert_array_equal(bad, 0)
    assert np.all(np.abs(err) > 0.05)  # three keypoints cannot be a PnP: no restart


@pytest.mark.slow
def test_a_tracking_filter_steps_as_without_recovery():
    *_, v_plain = run(0.002)
    err, n_used, bad, v = run(0.002, reinit_after=1)
    assert np.all(n_used == len(X_O)) and np.all(bad == 0)
    np.testing.assert_allclose(v, v_plain, rtol=0, atol=1e-6)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(reinit_after=0), "reinit_after"),
        (dict(reinit_after=True), "reinit_after"),
        (dict(reinit_after=2.5), "reinit_after"),
        (dict(reinit_after=5, reinit_min_keypoints=3), "reinit_min_keypoints"),
        (dict(reinit_after=5, reinit_max_rmse_px=0.0), "reinit_max_rmse_px"),
        (dict(reinit_after=5, reinit_max_rmse_px="5 px"), "reinit_max_rmse_px"),
        (dict(reinit_after=5, reinit_max_rmse_px=None), "reinit_max_rmse_px"),
        (dict(q_inflation="ten"), "q_inflation"),
    ],
)
def test_bad_recovery_settings_are_errors_naming_them(kw, match):
    with pytest.raises(ValueError, match=match):
        servo.ekf_controller(X32, K32, DT, **kw)
