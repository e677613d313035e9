"""Specification of jaxvs.trials: the paper's trial sampler (Section VI-A) as a function of a key.

Object frame z up; a camera "looking straight down" has ``C_oc = diag(1, -1, -1)``. Desired
camera 0.15 m above +-0.05 m per axis; initial camera 0.30 m above +-0.10 m per axis, rotated
about its own centre by ``exp(r)``, ``r`` uniform in +-75 degrees per component, rejected until
the object is in view. 1000 trials are sampled once (float32, as in the episodes).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import HEIGHT, WIDTH, X_O, K
from scipy.spatial.transform import Rotation

from jaxvs import metrics, trials

F32 = np.float32
X32 = jnp.asarray(X_O, F32)
K32 = jnp.asarray(K, F32)
CFG = trials.TrialConfig()
N_TRIALS = 1000
DOWN = np.diag([1.0, -1.0, -1.0])  # C_oc of a camera looking straight down

_sample_batch = jax.jit(trials.sample_batch, static_argnums=(1, 4))
_sample = jax.jit(trials.sample, static_argnums=3)


@functools.cache
def batch(seed=0):
    return jax.device_get(_sample_batch(jax.random.PRNGKey(seed), N_TRIALS, X32, K32, CFG))


def _T_oc(T_co):
    return np.linalg.inv(np.asarray(T_co, np.float64))


def test_desired_camera_is_above_the_object_looking_down():
    tr = batch()
    c = np.asarray(metrics.camera_centre(tr.T_cdo))
    h, d = CFG.height_desired, CFG.desired_offset
    assert np.all((c[:, 2] >= h - d - 1e-6) & (c[:, 2] <= h + d + 1e-6))
    assert np.all(np.abs(c[:, :2]) <= d + 1e-6)
    # The offsets fill the box (uniform): the extremes come close to the bounds.
    assert np.all(np.abs(c - [0, 0, h]).max(0) > 0.95 * d)
    # Optical axis -z_o, x axis x_o: C_oc = diag(1, -1, -1).
    C_oc = _T_oc(tr.T_cdo)[:, :3, :3]
    np.testing.assert_allclose(C_oc, np.broadcast_to(DOWN, C_oc.shape), atol=1e-6)


def test_initial_camera_centre_is_in_the_configured_box():
    tr = batch()
    c = np.asarray(metrics.camera_centre(tr.T_co))
    h, d = CFG.height_initial, CFG.initial_offset
    assert np.all((c[:, 2] >= h - d - 1e-6) & (c[:, 2] <= h + d + 1e-6))
    assert np.all(np.abs(c[:, :2]) <= d + 1e-6)


def _initial_rotations(tr):
    """The rotation vectors ``r`` with ``C_oc = diag(1, -1, -1) exp(r)`` (SciPy)."""
    C_oc = _T_oc(tr.T_co)[:, :3, :3]
    return Rotation.from_matrix(DOWN.T @ C_oc).as_rotvec()


def test_every_trial_starts_in_view_for_the_default_config():
    # A single candidate is in view with probability ~5.5 % for this object (~3 % at the
    # grasping range of 105 degrees), so 64 candidates left ~2.5 % of the trials out of view
    # (~14 % for grasping); the default of 512 makes that ~1e-13 (~1e-7).
    tr = batch()
    assert np.all(tr.in_view), f"{int((~tr.in_view).sum())}/{N_TRIALS} trials not in view"


def test_few_candidates_leave_some_trials_out_of_view_and_say_so():
    # With 16 candidates (1 - 0.055)^16 ~ 40 % of the trials find no view: in_view reports it.
    cfg = trials.TrialConfig(candidates=16)
    tr = jax.device_get(_sample_batch(jax.random.PRNGKey(0), N_TRIALS, X32, K32, cfg))
    frac_out = np.mean(~tr.in_view)
    assert 0.3 < frac_out < 0.5
    # An out-of-view trial is a real out-of-view start (some keypoint outside or behind).
    T = np.asarray(tr.T_co, np.float64)[~tr.in_view]
    p = np.einsum("bij,nj->bni", T[:, :3, :3], X_O) + T[:, None, :3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = p[..., :2] / p[..., 2:] @ K[:2, :2].T + K[:2, 2]
    m = CFG.margin_px + 1e-3  # clearly inside only (float32 sampling vs float64 reference)
    inside = (uv[..., 0] >= m) & (uv[..., 0] < WIDTH - m) & (uv[..., 1] >= m)
    inside &= (uv[..., 1] < HEIGHT - m) & (p[..., 2] > 0.02)
    assert not np.any(np.all(inside, axis=-1))


def test_in_view_trials_have_all_keypoints_inside_the_image_in_front():
    tr = batch()
    T = np.asarray(tr.T_co, np.float64)[tr.in_view]
    assert T.shape[0] > 0.9 * N_TRIALS
    p = np.einsum("bij,nj->bni", T[:, :3, :3], X_O) + T[:, None, :3, 3]
    assert np.all(p[..., 2] > 0.02)
    uv = p[..., :2] / p[..., 2:] @ K[:2, :2].T + K[:2, 2]
    m = CFG.margin_px - 1e-3  # float32 sampling vs float64 reference
    assert np.all((uv[..., 0] >= m) & (uv[..., 0] < WIDTH - m))
    assert np.all((uv[..., 1] >= m) & (uv[..., 1] < HEIGHT - m))


def test_initial_rotation_statistics_after_rejection():
    tr = batch()
    r = _initial_rotations(tr)[tr.in_view]
    angle = np.rad2deg(np.linalg.norm(r, axis=-1))
    comp = np.rad2deg(np.abs(r))
    axis_o = _T_oc(tr.T_co)[tr.in_view][:, :3, 2]  # optical axis in the object frame
    tilt = np.rad2deg(np.arccos(np.clip(-axis_o[:, 2], -1.0, 1.0)))
    print(
        f"\ninitial rotation from straight down over {len(r)} accepted trials: "
        f"mean {angle.mean():.1f} deg, median {np.median(angle):.1f}, "
        f"90% {np.percentile(angle, 90):.1f}, max {angle.max():.1f}; "
        f">45 deg: {np.mean(angle > 45):.1%}; per-axis |r| max {comp.max(0).round(1)}; "
        f"optical-axis tilt mean {tilt.mean():.1f}, max {tilt.max():.1f} deg"
    )
    lim = CFG.max_rotation_deg
    assert np.all(comp <= lim + 1e-3)
    assert angle.max() <= np.sqrt(3) * lim + 1e-3
    assert np.mean(angle > 45.0) > 0.05
    # The rejection of out-of-view starts makes the accepted tilts smaller than the proposal's:
    # r uniform in the cube has E|r| ~ 0.96 lim (~72 degrees).
    assert angle.mean() < 0.96 * lim


def test_sampling_is_deterministic_by_seed():
    a = _sample(jax.random.PRNGKey(7), X32, K32, CFG)
    b = _sample(jax.random.PRNGKey(7), X32, K32, CFG)
    c = _sample(jax.random.PRNGKey(8), X32, K32, CFG)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.allclose(np.asarray(a.T_co), np.asarray(c.T_co))
    assert not np.allclose(np.asarray(a.T_cdo), np.asarray(c.T_cdo))
    # sample_batch uses one key per trial from jax.random.split(key, n).
    keys = jax.random.split(jax.random.PRNGKey(0), N_TRIALS)
    tr = batch()
    for i in (0, 3, 999):
        one = _sample(keys[i], X32, K32, CFG)
        np.testing.assert_allclose(np.asarray(one.T_co), tr.T_co[i], atol=1e-6)
        np.testing.assert_allclose(np.asarray(one.T_cdo), tr.T_cdo[i], atol=1e-6)


def test_trials_are_valid_poses_in_the_dtype_of_the_model():
    tr = batch()
    assert tr.T_co.dtype == np.float32 and tr.T_cdo.dtype == np.float32
    for T in (np.asarray(tr.T_co, np.float64), np.asarray(tr.T_cdo, np.float64)):
        C = T[:, :3, :3]
        np.testing.assert_allclose(
            C @ np.swapaxes(C, -1, -2), np.broadcast_to(np.eye(3), C.shape), atol=1e-5
        )
        np.testing.assert_allclose(np.linalg.det(C), 1.0, atol=1e-5)
        np.testing.assert_array_equal(T[:, 3], np.broadcast_to([0, 0, 0, 1], T[:, 3].shape))


def test_in_view_is_false_when_no_candidate_is_visible():
    # A margin larger than the image: no candidate can be accepted; the sampler says so.
    cfg = trials.TrialConfig(margin_px=400.0, candidates=8)
    tr = _sample(jax.random.PRNGKey(0), X32, K32, cfg)
    assert not bool(tr.in_view)
    assert np.all(np.isfinite(np.asarray(tr.T_co)))


def test_zero_rotation_range_starts_looking_straight_down():
    cfg = trials.TrialConfig(max_rotation_deg=0.0, candidates=8)
    tr = _sample(jax.random.PRNGKey(2), X32, K32, cfg)
    assert bool(tr.in_view)
    np.testing.assert_allclose(_T_oc(tr.T_co)[:3, :3], DOWN, atol=1e-6)


def test_camera_above():
    T_oc = np.asarray(trials.camera_above([0.01, -0.02, 0.03], 0.15, jnp.float64))
    np.testing.assert_allclose(T_oc[:3, :3], DOWN)
    np.testing.assert_allclose(T_oc[:3, 3], [0.01, -0.02, 0.18])


def test_model_keypoints_may_be_a_list_and_give_the_trial_of_the_array():
    key = jax.random.PRNGKey(4)
    cfg = trials.TrialConfig(candidates=8)
    a = trials.sample(key, jnp.asarray(X_O), K, cfg)
    b = trials.sample(key, X_O.tolist(), K, cfg)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("X_o", [X32.T, np.zeros((8, 3), int)])
def test_bad_model_keypoints_are_an_error_naming_X_o(X_o):
    with pytest.raises(ValueError, match=r"^X_o must"):
        trials.sample(jax.random.PRNGKey(0), X_o, K32)


@pytest.mark.parametrize("candidates", [0, -1, 2.0, True])
def test_candidates_must_be_a_positive_int(candidates):
    with pytest.raises(ValueError, match=r"^candidates must be an int >= 1"):
        trials.TrialConfig(candidates=candidates)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("height_desired", 0.0),
        ("height_desired", -0.15),
        ("height_initial", float("nan")),
        ("desired_offset", -0.01),
        ("initial_offset", float("inf")),
        ("max_rotation_deg", -1.0),
        ("max_rotation_deg", 200.0),
        ("margin_px", -5.0),
        ("margin_px", "10"),
        ("width", 0),
        ("height", 480.0),
    ],
)
def test_a_bad_trial_setting_is_an_error_naming_it(field, value):
    # A camera at or below the part, a negative offset, a rotation range past 180 degrees or an
    # empty image would give trials that are all out of view (or nonsense) without a word.
    with pytest.raises(ValueError, match=rf"^{field} must"):
        trials.TrialConfig(**{field: value})


def test_the_trial_settings_in_use_are_valid():
    trials.TrialConfig()
    trials.TrialConfig(max_rotation_deg=105.0)  # the grasping trials
    trials.TrialConfig(max_rotation_deg=0.0, margin_px=400.0, desired_offset=0.0)


@pytest.mark.parametrize("n", [-1, 2.0, None])
def test_batch_size_must_be_an_int_of_at_least_zero(n):
    with pytest.raises(ValueError, match=r"^n must be an int >= 0"):
        trials.sample_batch(jax.random.PRNGKey(0), n, X32, K32)


def test_empty_batch_is_an_empty_trial():
    tr = trials.sample_batch(jax.random.PRNGKey(0), 0, X32, K32, trials.TrialConfig(candidates=8))
    assert tr.T_co.shape == (0, 4, 4) and tr.in_view.shape == (0,)
