"""Properties of the evaluation metrics (jaxvs.metrics, paper Section VI-C)."""

import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from jaxvs import metrics, se3, so3

POINTS = np.random.default_rng(0).uniform(-0.05, 0.05, (30, 3))

# Jitted once per shape: hypothesis calls these many times, and eager dispatch is slow.
_add = jax.jit(metrics.add)
_add_s = jax.jit(metrics.add_s)
_te = jax.jit(metrics.translation_error)
_re = jax.jit(metrics.rotation_error)
_centre = jax.jit(metrics.camera_centre)
_lr = jax.jit(metrics.length_ratio)
_pearson = jax.jit(metrics.pearson)
_path_length = jax.jit(metrics.path_length)
_success = jax.jit(metrics.success)
_exp = jax.jit(se3.exp)
_from_rot = jax.jit(lambda phi: se3.from_rt(so3.exp(phi), jnp.zeros(3, phi.dtype)))


def _pose(seed, trans=0.1, rot=1.0):
    rng = np.random.default_rng(seed)
    xi = np.concatenate([rng.uniform(-trans, trans, 3), rng.uniform(-rot, rot, 3)])
    return np.asarray(_exp(xi))


_poses = st.integers(0, 2**31 - 1).map(_pose)


@settings(max_examples=20, deadline=None)
@given(T=_poses)
def test_identical_poses_give_zero_errors(T):
    assert float(_add(T, T, POINTS)) == pytest.approx(0.0, abs=1e-15)
    assert float(_add_s(T, T, POINTS)) == pytest.approx(0.0, abs=1e-15)
    assert float(_te(T, T)) == pytest.approx(0.0, abs=1e-12)
    assert float(_re(T, T)) == pytest.approx(0.0, abs=1e-7)


@settings(max_examples=20, deadline=None)
@given(T=_poses, offset=hnp.arrays(np.float64, 3, elements=st.floats(-0.2, 0.2)))
def test_add_of_a_translation_offset_is_the_offset_norm(T, offset):
    T_shift = T.copy()
    T_shift[:3, 3] += offset
    expected = np.linalg.norm(offset)
    assert float(_add(T_shift, T, POINTS)) == pytest.approx(expected, abs=1e-12)


def test_add_s_is_zero_under_a_symmetry_rotation_while_add_is_not():
    # A square of points is symmetric under a quarter turn about its normal.
    square = np.array(
        [[0.05, 0.05, 0.0], [-0.05, 0.05, 0.0], [-0.05, -0.05, 0.0], [0.05, -0.05, 0.0]]
    )
    T_gt = np.asarray(se3.from_rt(np.eye(3), np.array([0.0, 0.0, 0.3])))
    T_sym = T_gt @ np.asarray(se3.from_rt(so3.exp(np.array([0.0, 0.0, np.pi / 2])), np.zeros(3)))
    assert float(_add_s(T_sym, T_gt, square)) == pytest.approx(0.0, abs=1e-12)
    assert float(_add(T_sym, T_gt, square)) == pytest.approx(0.1, abs=1e-12)


@settings(max_examples=20, deadline=None)
@given(T_a=_poses, T_b=_poses)
def test_add_s_never_exceeds_add(T_a, T_b):
    assert float(_add_s(T_a, T_b, POINTS)) <= float(_add(T_a, T_b, POINTS)) + 1e-15


@settings(max_examples=30, deadline=None)
@given(
    T=_poses,
    axis=hnp.arrays(np.float64, 3, elements=st.floats(-1, 1)).filter(
        lambda a: np.linalg.norm(a) > 1e-3
    ),
    angle=st.floats(0.0, 3.1),
)
def test_rotation_error_recovers_a_known_angle(T, axis, angle):
    # Current camera rotated about its centre by `angle` from the desired one.
    R = np.asarray(_from_rot(angle * axis / np.linalg.norm(axis)))
    T_co = R @ T
    assert float(_re(T_co, T)) == pytest.approx(angle, abs=1e-9)
    assert float(_te(T_co, T)) == pytest.approx(0.0, abs=1e-12)


@settings(max_examples=20, deadline=None)
@given(T_co=_poses, T_cdo=_poses)
def test_translation_error_is_the_distance_between_camera_centres(T_co, T_cdo):
    d = np.linalg.norm(_centre(T_co) - _centre(T_cdo))
    assert float(_te(T_co, T_cdo)) == pytest.approx(d, abs=1e-12)


def test_path_length_of_a_known_polyline():
    p = np.array([[0.0, 0, 0], [3, 0, 0], [3, 4, 0], [3, 4, 12]])
    assert float(_path_length(p)) == pytest.approx(19.0, abs=1e-12)
    assert float(_path_length(p[:1])) == 0.0


def test_path_length_mask_joins_the_valid_samples_only():
    p = np.array(
        [[0.0, 0, 0], [np.nan, 0, 0], [3, 0, 0], [3, 4, 0], [100, 100, 100], [np.inf, 0, 0]]
    )
    mask = np.array([True, False, True, True, False, False])
    assert float(_path_length(p, mask)) == pytest.approx(7.0, abs=1e-12)
    assert float(_path_length(p, np.zeros(6, bool))) == 0.0
    # Leading masked samples start the path at the first valid one.
    mask2 = np.array([False, False, True, True, False, False])
    assert float(_path_length(p, mask2)) == pytest.approx(4.0, abs=1e-12)


@settings(max_examples=20, deadline=None)
@given(
    a=hnp.arrays(np.float64, 3, elements=st.floats(-1, 1)),
    b=hnp.arrays(np.float64, 3, elements=st.floats(-1, 1)),
)
def test_length_ratio_is_one_for_a_straight_path(a, b):
    assume(np.linalg.norm(a - b) > 1e-3)
    t = np.linspace(0.0, 1.0, 50)[:, None] ** 2  # non-uniform steps along the segment
    path = a + t * (b - a)
    assert float(_lr(path, a, b)) == pytest.approx(1.0, abs=1e-9)


@settings(max_examples=20, deadline=None)
@given(path=hnp.arrays(np.float64, (10, 3), elements=st.floats(-1, 1)))
def test_length_ratio_is_at_least_one_from_start_to_desired(path):
    assume(np.linalg.norm(path[-1] - path[0]) > 1e-3)
    assert float(_lr(path, path[0], path[-1])) >= 1.0 - 1e-12


def test_length_ratio_is_finite_without_displacement():
    path = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.0, 0, 0]])
    lr = float(_lr(path, path[0], path[0]))
    assert np.isfinite(lr) and lr == pytest.approx(0.02 / 1e-9)
    assert float(_lr(np.zeros((3, 3)), np.zeros(3), np.zeros(3))) == 0.0


def test_success_requires_stopping_and_an_accurate_pose():
    T_cdo = np.asarray(se3.from_rt(np.eye(3), np.array([0.0, 0.0, 0.15])))
    diameter = 0.1
    near = T_cdo.copy()
    near[:3, 3] += [0.005, 0.0, 0.0]  # ADD 5 mm < 10 mm
    far = T_cdo.copy()
    far[:3, 3] += [0.02, 0.0, 0.0]  # ADD 20 mm
    still = np.zeros(6)
    moving_lin = np.array([0.01, 0, 0, 0, 0, 0])
    moving_ang = np.array([0, 0, 0, 0, 0, 0.05])
    assert bool(_success(still, near, T_cdo, POINTS, diameter))
    assert not bool(_success(still, far, T_cdo, POINTS, diameter))
    assert not bool(_success(moving_lin, near, T_cdo, POINTS, diameter))
    assert not bool(_success(moving_ang, near, T_cdo, POINTS, diameter))
    assert not bool(_success(np.full(6, np.nan), near, T_cdo, POINTS, diameter))
    batch = _success(np.stack([still, moving_lin]), np.stack([near, near]), T_cdo, POINTS, diameter)
    np.testing.assert_array_equal(batch, [True, False])


def test_wilson_interval_matches_the_reference_for_25_of_30():
    low, high = metrics.wilson_interval(25, 30)
    # Hand computation with z = 1.959964 (and scipy.stats.binomtest(...).proportion_ci("wilson")).
    assert float(low) == pytest.approx(0.6643565, abs=1e-6)
    assert float(high) == pytest.approx(0.9266346, abs=1e-6)
    scipy_stats = pytest.importorskip("scipy.stats")
    ref = scipy_stats.binomtest(25, 30).proportion_ci(confidence_level=0.95, method="wilson")
    assert float(low) == pytest.approx(ref.low, abs=1e-12)
    assert float(high) == pytest.approx(ref.high, abs=1e-12)


def test_wilson_interval_edge_cases_stay_in_the_unit_interval():
    k = jnp.array([0, 30, 0, 7])
    n = jnp.array([30, 30, 0, 10])
    low, high = jax.jit(metrics.wilson_interval)(k, n)
    assert float(low[0]) == 0.0 and 0.0 < float(high[0]) < 0.2
    assert float(high[1]) == 1.0 and 0.8 < float(low[1]) < 1.0
    assert (float(low[2]), float(high[2])) == (0.0, 1.0)
    assert float(low[3]) < 0.7 < float(high[3])
    with pytest.raises(ValueError, match="confidence"):
        metrics.wilson_interval(1, 2, confidence=1.5)


@settings(max_examples=30, deadline=None)
@given(
    a=hnp.arrays(np.float64, 12, elements=st.floats(-10, 10)),
    b=hnp.arrays(np.float64, 12, elements=st.floats(-10, 10)),
)
def test_pearson_matches_numpy_corrcoef(a, b):
    assume(np.std(a) > 1e-3 and np.std(b) > 1e-3)
    assert float(_pearson(a, b)) == pytest.approx(np.corrcoef(a, b)[0, 1], abs=1e-10)


def test_pearson_with_a_mask_equals_the_subset():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=20), rng.normal(size=20)
    mask = rng.uniform(size=20) < 0.6
    a_g = np.where(mask, a, np.nan)  # masked entries may be anything
    r = jax.jit(metrics.pearson)(a_g, b, mask)
    assert float(r) == pytest.approx(np.corrcoef(a[mask], b[mask])[0, 1], abs=1e-12)


def test_pearson_without_variance_is_zero():
    a = np.full(8, 0.1)
    b = np.arange(8.0)
    assert float(_pearson(a, b)) == 0.0
    assert float(_pearson(b, b, np.eye(8, dtype=bool)[0])) == 0.0  # a single sample
    assert float(_pearson(b, 2.0 * b + 1.0)) == pytest.approx(1.0, abs=1e-12)


def test_summarize_averages_over_successful_trials_only():
    ok = np.array([True, False, True, True, False])
    te = np.array([0.001, 5.0, 0.003, 0.002, np.nan])
    re = np.array([0.01, 1.0, 0.03, 0.02, 2.0])
    lr = np.array([1.1, 9.0, 1.3, 1.2, 0.0])
    out = metrics.summarize(ok, te, re, lr)
    assert out["n_trials"] == 5 and out["n_success"] == 3
    assert out["sr"] == pytest.approx(0.6)
    low, high = metrics.wilson_interval(3, 5)
    assert out["sr_ci"] == [pytest.approx(float(low)), pytest.approx(float(high))]
    assert out["te_mean"] == pytest.approx(0.002) and out["te_std"] == pytest.approx(
        np.std([1, 3, 2]) * 1e-3
    )
    assert out["re_mean"] == pytest.approx(0.02) and out["lr_mean"] == pytest.approx(1.2)
    assert out["lr_std"] == pytest.approx(np.std([1.1, 1.3, 1.2]))


def test_summarize_without_success_reports_none():
    out = metrics.summarize(np.zeros(4, bool), np.ones(4), np.ones(4), np.ones(4))
    assert out["n_success"] == 0 and out["sr"] == 0.0 and out["sr_ci"][0] == 0.0
    for key in ("te_mean", "te_std", "re_mean", "re_std", "lr_mean", "lr_std"):
        assert out[key] is None
    empty = metrics.summarize(np.zeros(0, bool), [], [], [])
    assert empty["sr"] is None and empty["sr_ci"] is None


def test_pose_metrics_broadcast_over_batches_and_match_a_loop():
    Ts = np.stack([_pose(i) for i in range(6)])
    T_gt = _pose(99)
    for fn, one in ((metrics.add, _add), (metrics.add_s, _add_s)):
        batched = jax.jit(fn)(Ts, T_gt, POINTS)  # leading batch dimensions broadcast
        assert batched.shape == (6,)
        np.testing.assert_allclose(batched, [one(T, T_gt, POINTS) for T in Ts], rtol=1e-12)
    for fn, one in ((metrics.translation_error, _te), (metrics.rotation_error, _re)):
        batched = jax.jit(jax.vmap(fn, in_axes=(0, None)))(Ts, T_gt)
        np.testing.assert_allclose(batched, [one(T, T_gt) for T in Ts], rtol=1e-12)


def test_float32_in_float32_out():
    T = _pose(3).astype(np.float32)
    T_gt = _pose(4).astype(np.float32)
    P = POINTS.astype(np.float32)
    for value in (
        _add(T, T_gt, P),
        _add_s(T, T_gt, P),
        _te(T, T_gt),
        _re(T, T_gt),
        _path_length(P),
        _lr(P, P[0], P[-1]),
        _pearson(P[:, 0], P[:, 1]),
    ):
        assert value.dtype == jnp.float32


def _raises_naming(name, fn, *args):
    with pytest.raises(ValueError) as exc:
        fn(*args)
    assert re.search(rf"\b{name}\b", str(exc.value)), str(exc.value)


def test_bad_shapes_raise_naming_the_argument():
    T = _pose(0)
    _raises_naming("points", metrics.add, T, T, POINTS[:, :2])
    _raises_naming("T_gt", metrics.add_s, T, T[:3], POINTS)
    _raises_naming("T_cdo", metrics.translation_error, T, T[:, :3])
    _raises_naming("positions", metrics.path_length, POINTS[:, :2])
    _raises_naming("mask", metrics.path_length, POINTS, np.ones(3, bool))
    _raises_naming("p_desired", metrics.length_ratio, POINTS, POINTS[0], POINTS[1, :2])
    _raises_naming("v_final", metrics.success, np.zeros(5), T, T, POINTS, 0.1)
    _raises_naming("b", metrics.pearson, np.ones(4), np.ones(5))
    _raises_naming("te", metrics.summarize, np.ones(3, bool), np.ones(2), np.ones(3), np.ones(3))


@pytest.mark.parametrize(
    "fn, extra",
    [(metrics.add, ()), (metrics.add_s, ()), (metrics.success, (0.1,))],
    ids=["add", "add_s", "success"],
)
def test_pose_metrics_need_at_least_one_model_point(fn, extra):
    # Seen before: add gave NaN, add_s a NumPy error about a zero-size reduction.
    T = _pose(0)
    args = (np.zeros(6), T, T) if fn is metrics.success else (T, T)
    with pytest.raises(ValueError, match=r"\bpoints\b.*at least one row"):
        fn(*args, np.zeros((0, 3)), *extra)


def test_pearson_of_no_samples_is_zero():
    empty = np.zeros(0)
    assert float(metrics.pearson(empty, empty)) == 0.0
    assert float(_pearson(empty, empty)) == 0.0


@pytest.mark.parametrize("scale", [1e-30, 1e-12, 1e12, 1e30])
def test_pearson_is_scale_invariant_in_float32(scale):
    # The sums of squares of unscaled data overflowed (or underflowed) float32 and gave 0.
    x = np.arange(30.0, dtype=np.float32)
    y = (x + np.sin(x)).astype(np.float32)
    r = float(_pearson(x, y))
    assert float(_pearson((scale * x).astype(np.float32), y)) == pytest.approx(r, rel=1e-6)
    assert float(_pearson(x, (scale * y).astype(np.float32))) == pytest.approx(r, rel=1e-6)


@pytest.mark.parametrize("which", ["p_start", "p_desired", "positions"])
def test_length_ratio_of_a_non_finite_input_is_nan(which):
    args = dict(
        positions=np.linspace([0, 0, 0], [1, 0, 0], 5),
        p_start=np.zeros(3),
        p_desired=np.array([1.0, 0, 0]),
    )
    args[which] = np.where(np.ones_like(args[which], bool), np.inf, args[which])
    assert np.isnan(float(_lr(args["positions"], args["p_start"], args["p_desired"])))


@pytest.mark.parametrize("success", [[1, 0, 0.2], [True, np.nan, False], ["yes", "no", "no"]])
def test_summarize_refuses_successes_that_are_not_booleans(success):
    # Not booleans: astype(bool) would count 0.2 and NaN as successes.
    with pytest.raises(ValueError, match=r"^success must be booleans"):
        metrics.summarize(success, np.zeros(3), np.zeros(3), np.zeros(3))


def test_summarize_takes_zeros_and_ones_as_booleans():
    as_int = metrics.summarize([1, 0, 1], np.zeros(3), np.zeros(3), np.ones(3))
    as_bool = metrics.summarize([True, False, True], np.zeros(3), np.zeros(3), np.ones(3))
    assert as_int == as_bool


@pytest.mark.parametrize("k, n", [(6, 5), (-1, 5), (np.array([1, 7]), np.array([5, 5]))])
def test_wilson_interval_refuses_counts_outside_zero_to_trials(k, n):
    with pytest.raises(ValueError, match=r"^successes must lie in \[0, trials\]"):
        metrics.wilson_interval(k, n)


# Camera-pose success: TE <= te_max and RE <= re_max_deg


def _camera_case(te, re_deg, seed=0):
    """``(T_co, T_cdo)`` (4, 4) float64 whose ``T_cdc = T_cdo T_co^-1`` has a translation of norm
    ``te`` (m) and a rotation of ``re_deg`` (degrees), both along random axes, with the desired
    camera 15 cm from a turned object (so ``|t_co - t_cdo|`` is not TE)."""
    rng = np.random.default_rng(seed)
    axis, direction = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))
    T_cdc = np.asarray(se3.from_rt(so3.exp(np.deg2rad(re_deg) * axis), te * direction))
    T_cdo = np.asarray(
        se3.from_rt(so3.exp(np.array([0.3, -0.2, 0.5])), np.array([0.02, -0.01, 0.15]))
    )
    return np.linalg.inv(T_cdc) @ T_cdo, T_cdo


# (te_max, re_max_deg) and, per case, (TE m, RE deg, expected). Margins: 2 um and 0.002 deg,
# hundreds of times what float32 rounds TE and RE by at these sizes.
_CAMERA_CASES = {
    (0.010, 5.0): [
        (0.010 - 2e-6, 5.0 - 2e-3, True),
        (0.010 + 2e-6, 4.9, False),
        (0.009, 5.0 + 2e-3, False),
        (0.010 + 2e-6, 5.0 + 2e-3, False),
        (0.0, 0.0, True),
    ],
    (0.002, 1.0): [
        (0.002 - 2e-6, 1.0 - 2e-3, True),
        (0.002 + 2e-6, 0.5, False),
        (0.001, 1.0 + 2e-3, False),
        (0.005, 3.0, False),  # inside the defaults: the thresholds given must be used
    ],
    (0.05, 180.0): [(0.03, 179.0, True), (0.05 + 2e-6, 10.0, False)],
}


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("limits", list(_CAMERA_CASES), ids=str)
def test_camera_success_just_inside_and_outside_each_threshold(limits, dtype):
    cases = _CAMERA_CASES[limits]
    pairs = [_camera_case(te, re, seed=i) for i, (te, re, _) in enumerate(cases)]
    T_co = np.stack([p[0] for p in pairs]).astype(dtype)
    T_cdo = np.stack([p[1] for p in pairs]).astype(dtype)
    expected = [ok for *_, ok in cases]
    # The cases are what they say: TE and RE as built, to far below the margins.
    np.testing.assert_allclose(_te(T_co, T_cdo), [c[0] for c in cases], atol=2e-7)
    np.testing.assert_allclose(np.rad2deg(_re(T_co, T_cdo)), [c[1] for c in cases], atol=2e-4)
    eager = metrics.camera_success(T_co, T_cdo, *limits)
    assert eager.dtype == bool and eager.shape == (len(cases),)
    np.testing.assert_array_equal(eager, expected)
    traced = jax.jit(metrics.camera_success)(T_co, T_cdo, *limits)  # thresholds as tracers
    np.testing.assert_array_equal(traced, expected)
    one = [bool(metrics.camera_success(a, b, *limits)) for a, b in zip(T_co, T_cdo, strict=True)]
    assert one == expected
    if limits == (0.010, 5.0):  # the defaults
        np.testing.assert_array_equal(metrics.camera_success(T_co, T_cdo), expected)


@pytest.mark.slow
def test_camera_success_broadcasts_one_desired_pose_over_a_batch():
    T_co, T_cdo = _camera_case(0.004, 2.0)
    far, _ = _camera_case(0.02, 2.0)
    out = metrics.camera_success(np.stack([[T_co, far], [far, T_co]]), T_cdo)
    np.testing.assert_array_equal(out, [[True, False], [False, True]])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_camera_success_of_a_non_finite_pose_is_false(dtype):
    T_co, T_cdo = _camera_case(0.0, 0.0)  # the very pose: True when finite
    rows = []
    for which, (i, j), value in [
        ("T_co", (0, 3), np.nan),  # translation
        ("T_co", (1, 2), np.inf),  # rotation
        ("T_co", (3, 0), np.nan),  # the bottom row, which TE and RE never read
        ("T_co", (3, 3), np.inf),
        ("T_cdo", (2, 1), -np.inf),
        ("T_cdo", (3, 1), np.nan),
    ]:
        a, b = T_co.copy(), T_cdo.copy()
        (a if which == "T_co" else b)[i, j] = value
        rows.append((a, b))
    rows.append((T_co, T_cdo))
    a, b = (np.stack(x).astype(dtype) for x in zip(*rows, strict=True))
    expected = [False] * (len(rows) - 1) + [True]
    np.testing.assert_array_equal(metrics.camera_success(a, b), expected)
    np.testing.assert_array_equal(jax.jit(metrics.camera_success)(a, b), expected)
    np.testing.assert_array_equal(metrics.camera_success(a, b, 1e9, 180.0), expected)


@pytest.mark.parametrize(
    "name, te_max, re_max_deg",
    [
        ("te_max", 0.0, 5.0),
        ("te_max", -0.01, 5.0),
        ("te_max", np.nan, 5.0),
        ("te_max", np.inf, 5.0),
        ("re_max_deg", 0.01, 0.0),
        ("re_max_deg", 0.01, -5.0),
        ("re_max_deg", 0.01, 180.5),
        ("re_max_deg", 0.01, np.nan),
        ("re_max_deg", 0.01, np.inf),
        ("re_max_deg", 0.01, np.float32(-1.0)),
        ("te_max", jnp.asarray(-1.0), 5.0),  # a concrete JAX array is checked too
    ],
)
def test_camera_success_refuses_bad_thresholds_naming_them(name, te_max, re_max_deg):
    T_co, T_cdo = _camera_case(0.0, 0.0)
    _raises_naming(name, metrics.camera_success, T_co, T_cdo, te_max, re_max_deg)


def test_camera_success_accepts_a_half_turn_limit():
    T_co, T_cdo = _camera_case(0.0, 179.9)
    assert bool(metrics.camera_success(T_co, T_cdo, 0.01, 180))
    assert not bool(metrics.camera_success(T_co, T_cdo, 0.01, 179.8))


# Paired comparison of two methods on the same trials


def test_mcnemar_counts_the_discordant_pairs_and_gives_the_exact_binomial_p():
    # 7 trials where a alone succeeds, 1 where b alone does, 12 concordant ones that do not
    # count: p = 2 P[Binomial(8, 1/2) <= 1] = 2 * 9 / 256.
    a = np.array([1] * 7 + [0] + [1] * 6 + [0] * 6, bool)
    b = np.array([0] * 7 + [1] + [1] * 6 + [0] * 6, bool)
    out = metrics.mcnemar(a, b)
    assert (out["a_only"], out["b_only"]) == (7, 1)
    assert out["p"] == pytest.approx(18 / 256, rel=1e-12)
    assert metrics.mcnemar(b, a)["p"] == pytest.approx(out["p"], rel=1e-12)  # two-sided


def test_mcnemar_of_equal_methods_is_one_and_of_a_clean_sweep_small():
    a = np.array([True, False, True])
    assert metrics.mcnemar(a, a) == {"a_only": 0, "b_only": 0, "p": 1.0}
    assert metrics.mcnemar(np.ones(5, bool), np.zeros(5, bool))["p"] == pytest.approx(2 / 32)
    # Large n stays finite and exact: 150 trials, 20 against 5 discordant pairs.
    big_a = np.array([1] * 20 + [0] * 5 + [1] * 125, bool)
    big_b = np.array([0] * 20 + [1] * 5 + [1] * 125, bool)
    exact = 2 * sum(math.comb(25, i) for i in range(6)) / 2**25
    assert metrics.mcnemar(big_a, big_b)["p"] == pytest.approx(exact, rel=1e-10)


def test_mcnemar_refuses_unpaired_inputs():
    with pytest.raises(ValueError, match="a and b"):
        metrics.mcnemar(np.ones(3, bool), np.ones(4, bool))
    with pytest.raises(ValueError, match="a and b"):
        metrics.mcnemar(np.ones((2, 2), bool), np.ones((2, 2), bool))


def test_mcnemar_power_is_the_rejection_rate_of_simulated_paired_trials():
    n, p10, p01 = 40, 0.15, 0.05
    rng = np.random.default_rng(0)
    u = rng.random((4000, n))
    a = u < p10 + 0.7  # a alone (u < p10), both (p10 <= u < p10 + 0.7), b alone, neither
    b = (u >= p10) & (u < p10 + 0.7 + p01)
    rejected = np.mean([metrics.mcnemar(a[i], b[i])["p"] <= 0.05 for i in range(len(u))])
    exact = metrics.mcnemar_power(n, p10, p01)
    assert abs(exact - rejected) < 0.025, (exact, rejected)  # 4000 draws: sd about 0.008
    assert metrics.mcnemar_power(n, 0.1, 0.1) < 0.05  # no difference: at most the level


def test_mcnemar_detectable_is_where_the_power_reaches_its_target():
    d = metrics.mcnemar_detectable(150, 0.2)
    assert metrics.mcnemar_power(150, (0.2 + d) / 2, (0.2 - d) / 2) >= 0.8
    lower = d - 0.005
    assert metrics.mcnemar_power(150, (0.2 + lower) / 2, (0.2 - lower) / 2) < 0.8
    assert metrics.mcnemar_detectable(50, 0.2) > d  # fewer trials resolve less
    assert metrics.mcnemar_detectable(150, 0.04) is None  # 6 discordant pairs cannot reach it


def test_mcnemar_power_refuses_impossible_rates():
    with pytest.raises(ValueError, match="p_a_only"):
        metrics.mcnemar_power(10, 0.7, 0.5)
    with pytest.raises(ValueError, match="n must"):
        metrics.mcnemar_power(0, 0.1, 0.1)
    with pytest.raises(ValueError, match="discordant"):
        metrics.mcnemar_detectable(10, 0.0)
