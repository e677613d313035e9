"""Specification of jaxvs.control: probabilistic PBVS (paper Section V, CONVENTIONS.md).

``T_cdc = T_cdo T_co^-1``, ``v_c = -lambda [C_cdc^T t_cdc, theta u]``, ``Sigma_v = J P J^T``,
``h = 0.5 ln((2 pi e)^n det Sigma_v)``. References use NumPy/SciPy (``Rotation.as_rotvec``).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import T_CDO, T_CO, perturb, pose, prior_covariance, random_spd, rot, rotvec
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxvs import control, ekf

SETTINGS = settings(max_examples=40, deadline=None)

pbvs = jax.jit(control.pbvs_velocity)
velocity_jacobian = jax.jit(control.velocity_jacobian)
velocity_covariance = jax.jit(control.velocity_covariance)
entropy = jax.jit(control.entropy)
smooth_entropy_scale = jax.jit(control.smooth_entropy_scale)


def _vec(lo, hi, n=3):
    return st.lists(st.floats(lo, hi, allow_nan=False), min_size=n, max_size=n).map(np.array)


translations = st.tuples(st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.floats(0.15, 0.6)).map(
    np.array
)
# Current pose anywhere in front; the relative motion T_cdc within a ~100 degree turn of identity,
# so that theta u is away from the half-turn where log has two answers.
poses = st.tuples(_vec(-1.4, 1.4), translations).map(lambda a: pose(rot(a[0]), a[1]))
relative = st.tuples(_vec(-1.0, 1.0), _vec(-0.2, 0.2)).map(lambda a: pose(rot(a[0]), a[1]))
gains = st.floats(0.05, 5.0)


def pbvs_reference(T_co, T_cdo, gain):
    """The PBVS law computed independently with NumPy/SciPy."""
    T_cdc = T_cdo @ np.linalg.inv(T_co)
    C, t = T_cdc[:3, :3], T_cdc[:3, 3]
    return -gain * np.concatenate([C.T @ t, rotvec(C)])


def state_of(T, P, dtype=np.float64):
    return ekf.init(jnp.asarray(T, dtype), jnp.asarray(P, dtype))


# --------------------------------------------------------------------------------------------
# The control law
# --------------------------------------------------------------------------------------------


@SETTINGS
@given(T_co=poses, T_cdc=relative, gain=gains)
def test_pbvs_velocity_equals_closed_form(T_co, T_cdc, gain):
    T_cdo = T_cdc @ T_co
    v = np.asarray(pbvs(T_co, T_cdo, gain))
    np.testing.assert_allclose(v, pbvs_reference(T_co, T_cdo, gain), rtol=1e-9, atol=1e-12)


@SETTINGS
@given(T_co=poses, gain=gains)
def test_pbvs_velocity_is_zero_at_the_goal(T_co, gain):
    np.testing.assert_allclose(np.asarray(pbvs(T_co, T_co, gain)), np.zeros(6), atol=1e-12)


def test_pbvs_velocity_scales_linearly_with_gain():
    v1 = np.asarray(pbvs(T_CO, T_CDO, 1.0))
    np.testing.assert_allclose(np.asarray(pbvs(T_CO, T_CDO, 0.3)), 0.3 * v1, rtol=1e-13)


def test_pbvs_velocity_from_state_is_the_law_at_the_estimate():
    s = state_of(perturb(T_CO, [0.01, 0, -0.02, 0.1, 0.2, 0]), prior_covariance())
    np.testing.assert_allclose(
        np.asarray(control.pbvs_velocity_from_state(s, T_CDO, 0.7)),
        np.asarray(pbvs(ekf.pose(s), T_CDO, 0.7)),
        rtol=1e-14,
    )


def _central_difference(T_co, T_cdo, gain, h=1e-6):
    J = np.zeros((6, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        J[:, k] = (
            pbvs_reference(perturb(T_co, d), T_cdo, gain)
            - pbvs_reference(perturb(T_co, -d), T_cdo, gain)
        ) / (2 * h)
    return J


@SETTINGS
@given(T_co=poses, T_cdc=relative, gain=gains)
def test_velocity_jacobian_equals_central_difference_through_the_injection(T_co, T_cdc, gain):
    T_cdo = T_cdc @ T_co
    J = np.asarray(velocity_jacobian(state_of(T_co, np.eye(6)), T_cdo, gain))
    np.testing.assert_allclose(
        J, _central_difference(T_co, T_cdo, gain), rtol=1e-6, atol=1e-7 * gain
    )


def test_velocity_covariance_matches_monte_carlo_of_the_posterior():
    rng = np.random.default_rng(0)
    P = random_spd(rng, 6, cond=20, scale=1e-5)  # small: ~3 mm / 3 mrad standard deviations
    s = state_of(T_CO, P)
    Sigma = np.asarray(velocity_covariance(s, T_CDO, 0.5))
    dx = rng.multivariate_normal(np.zeros(6), P, 20000)

    @jax.jit
    @jax.vmap
    def sample(d):
        t, C = ekf.retract(s.t, s.C, d)
        return control.pbvs_velocity(ekf.pose(ekf.EKFState(t, C, s.P)), T_CDO, 0.5)

    v = np.asarray(sample(dx))
    empirical = np.cov(v, rowvar=False)
    assert np.linalg.norm(empirical - Sigma) / np.linalg.norm(Sigma) < 0.05


def test_velocity_covariance_is_J_P_Jt():
    rng = np.random.default_rng(1)
    s = state_of(T_CO, random_spd(rng, 6, scale=1e-4))
    J = np.asarray(velocity_jacobian(s, T_CDO, 0.5))
    np.testing.assert_allclose(
        np.asarray(velocity_covariance(s, T_CDO, 0.5)),
        J @ np.asarray(s.P) @ J.T,
        rtol=1e-10,
        atol=1e-18,
    )


# --------------------------------------------------------------------------------------------
# Entropy and the uncertainty-aware slow-down
# --------------------------------------------------------------------------------------------


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 6),
    log_scale=st.floats(-12.0, 2.0),
    dtype=st.sampled_from([np.float32, np.float64]),
)
def test_entropy_equals_gaussian_formula_from_slogdet(seed, n, log_scale, dtype):
    Sigma = random_spd(np.random.default_rng(seed), n, cond=100, scale=10.0**log_scale)
    sign, logdet = np.linalg.slogdet(Sigma)
    expected = 0.5 * (n * np.log(2 * np.pi * np.e) + logdet)
    h = entropy(Sigma.astype(dtype))
    assert sign > 0 and h.dtype == dtype
    tol = 1e-3 if dtype == np.float32 else 1e-10
    np.testing.assert_allclose(float(h), expected, rtol=tol, atol=tol)


def test_entropy_accepts_leading_batch_dimensions():
    rng = np.random.default_rng(2)
    Sigma = np.stack([random_spd(rng, 6, scale=1e-4) for _ in range(6)]).reshape(2, 3, 6, 6)
    expected = 0.5 * (6 * np.log(2 * np.pi * np.e) + np.linalg.slogdet(Sigma)[1])
    np.testing.assert_allclose(np.asarray(entropy(Sigma)), expected, rtol=1e-10)


NON_PD = {
    "negative definite": -np.eye(6),
    "zero": np.zeros((6, 6)),
    "singular": np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 0.0]),
    "indefinite": np.diag([1.0, -1e-3, 1.0, 1.0, 1.0, 1.0]),
    "rank one": np.outer(np.arange(1.0, 7.0), np.arange(1.0, 7.0)),
    "nan entry": np.where(np.eye(6) > 0, 1.0, np.nan),
}


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("name", list(NON_PD))
def test_entropy_of_a_non_positive_definite_matrix_is_plus_inf(name, dtype):
    h = entropy(NON_PD[name].astype(dtype))
    assert h.dtype == dtype
    assert float(h) == math.inf


def test_entropy_scale_is_the_hard_threshold_rule():
    h = np.array([-5.0, 1.999, 2.0, 2.001, 10.0])
    np.testing.assert_array_equal(
        np.asarray(control.entropy_scale(h, 2.0, 0.2)), [1.0, 1.0, 1.0, 0.2, 0.2]
    )
    assert float(control.entropy_scale(3.0, 2.0)) == pytest.approx(0.1)  # default slow factor


@SETTINGS
@given(
    h=st.lists(st.floats(-50.0, 50.0), min_size=2, max_size=20),
    width=st.floats(0.01, 10.0),
    slow=st.floats(0.0, 0.9),
)
def test_smooth_entropy_scale_is_monotone_decreasing_and_bounded(h, width, slow):
    h = np.sort(np.asarray(h))
    s = np.asarray(smooth_entropy_scale(h, 1.0, width, slow))
    assert np.all(np.diff(s) <= 0)
    assert np.all(s >= slow - 1e-15) and np.all(s <= 1.0 + 1e-15)


def test_smooth_entropy_scale_is_halfway_at_the_threshold():
    assert float(smooth_entropy_scale(2.0, 2.0, 0.5, 0.2)) == pytest.approx(0.6, rel=1e-14)


def test_smooth_entropy_scale_tends_to_the_hard_rule_as_width_vanishes():
    h = np.array([-3.0, 1.9, 1.99, 2.01, 2.1, 7.0])
    hard = np.asarray(control.entropy_scale(h, 2.0, 0.1))
    gaps = [
        np.abs(np.asarray(smooth_entropy_scale(h, 2.0, w, 0.1)) - hard).max()
        for w in (1.0, 0.1, 1e-2, 1e-3)
    ]
    assert all(b < a for a, b in zip(gaps, gaps[1:], strict=False))
    assert gaps[-1] < 1e-4


def test_scale_velocity_with_the_hard_rule_multiplies_by_the_scale():
    v = np.array([0.1, -0.2, 0.3, 0.01, -0.02, 0.03])
    fast, s_fast = control.scale_velocity(v, 1.0, 2.0, 0.25)
    slow, s_slow = control.scale_velocity(v, 3.0, 2.0, 0.25)
    assert float(s_fast) == 1.0 and float(s_slow) == 0.25
    np.testing.assert_allclose(np.asarray(fast), v, rtol=1e-15)
    np.testing.assert_allclose(np.asarray(slow), 0.25 * v, rtol=1e-15)


def test_scale_velocity_with_a_width_uses_the_smooth_rule():
    v = np.array([0.1, -0.2, 0.3, 0.01, -0.02, 0.03])
    out, s = control.scale_velocity(v, 2.3, 2.0, 0.1, smooth_width=0.5)
    expected = float(smooth_entropy_scale(2.3, 2.0, 0.5, 0.1))
    assert float(s) == pytest.approx(expected, rel=1e-14)
    np.testing.assert_allclose(np.asarray(out), expected * v, rtol=1e-14)


BAD_WIDTHS = [0.0, -1.0, math.inf, math.nan, np.float32(0.0)]
BAD_WIDTH_IDS = ["0", "-1", "inf", "nan", "f32 0"]


@pytest.mark.parametrize("width", BAD_WIDTHS, ids=BAD_WIDTH_IDS)
def test_smooth_entropy_scale_rejects_a_width_that_is_not_finite_and_positive(width):
    # Seen before: width 0 gave NaN at the threshold, a negative width reversed the rule.
    with pytest.raises(ValueError, match=r"\bwidth\b"):
        control.smooth_entropy_scale(1.0, 1.0, width)


@pytest.mark.parametrize("width", BAD_WIDTHS, ids=BAD_WIDTH_IDS)
def test_scale_velocity_rejects_a_smooth_width_that_is_not_finite_and_positive(width):
    with pytest.raises(ValueError, match=r"\bsmooth_width\b"):
        control.scale_velocity(np.ones(6), 1.0, 1.0, smooth_width=width)


def test_scale_velocity_scales_each_row_of_a_batch_by_its_own_entropy():
    v = np.arange(18.0).reshape(3, 6)
    out, s = control.scale_velocity(v, np.array([0.0, 5.0, 1.0]), 2.0, 0.5)
    np.testing.assert_array_equal(np.asarray(s), [1.0, 0.5, 1.0])
    np.testing.assert_array_equal(np.asarray(out), v * np.array([1.0, 0.5, 1.0])[:, None])


# --------------------------------------------------------------------------------------------
# jit, vmap, dtypes
# --------------------------------------------------------------------------------------------


def _trials(dtype, count=5, seed=3):
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(count):
        T = perturb(T_CO, rng.normal(0, [0.01] * 3 + [0.2] * 3))
        rows.append(
            dict(
                t=T[:3, 3], C=T[:3, :3], T=T,
                P=random_spd(rng, 6, cond=50, scale=1e-4),
                T_cdo=perturb(T_CDO, rng.normal(0, [0.01] * 3 + [0.1] * 3)),
                gain=rng.uniform(0.1, 2.0),
                Sigma=random_spd(rng, 6, cond=50, scale=1e-3),
                h=rng.uniform(-5, 5),
                v=rng.normal(0, 0.1, 6),
            )
        )  # fmt: skip
    return {k: np.stack([np.asarray(r[k], dtype) for r in rows]) for k in rows[0]}


def _st(a):
    return ekf.EKFState(t=a["t"], C=a["C"], P=a["P"])


CONTROL_CASES = {
    "pbvs_velocity": lambda a: control.pbvs_velocity(a["T"], a["T_cdo"], a["gain"]),
    "pbvs_velocity_from_state": lambda a: control.pbvs_velocity_from_state(
        _st(a), a["T_cdo"], a["gain"]
    ),
    "velocity_jacobian": lambda a: control.velocity_jacobian(_st(a), a["T_cdo"], a["gain"]),
    "velocity_covariance": lambda a: control.velocity_covariance(_st(a), a["T_cdo"], a["gain"]),
    "velocity_jacobian_analytic": lambda a: control.velocity_jacobian(
        _st(a), a["T_cdo"], a["gain"], jacobian="analytic"
    ),
    "velocity_and_covariance_analytic": lambda a: control.velocity_and_covariance(
        _st(a), a["T_cdo"], a["gain"], jacobian="analytic"
    ),
    "entropy": lambda a: control.entropy(a["Sigma"]),
    "entropy_scale": lambda a: control.entropy_scale(a["h"], 0.0, 0.2),
    "smooth_entropy_scale": lambda a: control.smooth_entropy_scale(a["h"], 0.0, 0.5, 0.2),
    "scale_velocity": lambda a: control.scale_velocity(a["v"], a["h"], 0.0, 0.2),
    "scale_velocity_smooth": lambda a: control.scale_velocity(
        a["v"], a["h"], 0.0, 0.2, smooth_width=0.5
    ),
}


@pytest.mark.parametrize("name", list(CONTROL_CASES))
def test_jit_vmap_over_trials_equals_python_loop(name):
    f = CONTROL_CASES[name]
    batch = _trials(np.float64)
    batched = jax.jit(jax.vmap(f))(batch)
    single = jax.jit(f)  # one trial at a time, compiled once
    rows = [single({k: x[i] for k, x in batch.items()}) for i in range(5)]
    looped = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *rows)
    for got, want in zip(
        jax.tree_util.tree_leaves(batched), jax.tree_util.tree_leaves(looped), strict=True
    ):
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("name", list(CONTROL_CASES))
def test_float32_inputs_give_float32_outputs(name):
    f = CONTROL_CASES[name]
    batch = _trials(np.float32)
    single = {k: x[0] for k, x in batch.items()}
    for out in (jax.eval_shape(f, single), jax.eval_shape(jax.vmap(f), batch)):
        for leaf in jax.tree_util.tree_leaves(out):
            assert leaf.dtype == jnp.float32, (name, leaf)


# --------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: control.pbvs_velocity(T_CO[:3], T_CDO, 1.0), "T_co"),
        (lambda: control.pbvs_velocity(T_CO.astype(np.int64), T_CDO, 1.0), "T_co"),
        (lambda: control.pbvs_velocity(T_CO, T_CDO[:, :3], 1.0), "T_cdo"),
        (lambda: control.pbvs_velocity(T_CO, np.eye(4, dtype=np.int32), 1.0), "T_cdo"),
        (lambda: control.scale_velocity(np.zeros(5), 1.0, 2.0), "v_c"),
        (lambda: control.scale_velocity(np.zeros(6, np.int64), 1.0, 2.0), "v_c"),
        (lambda: control.entropy(np.eye(6, dtype=np.int64)), "Sigma"),
        (lambda: control.entropy(np.zeros(6)), "Sigma"),
        (lambda: control.entropy(np.ones((6, 5))), "Sigma"),
    ],
    ids=[
        "T_co (3,4)", "T_co int", "T_cdo (4,3)", "T_cdo int", "v_c (5,)", "v_c int",
        "Sigma int", "Sigma (6,)", "Sigma (6,5)",
    ],
)  # fmt: skip
def test_bad_input_raises_value_error_naming_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()


@pytest.mark.slow
@pytest.mark.parametrize(
    "fn",
    [control.velocity_covariance, lambda *a: control.velocity_and_covariance(*a)[1]],
    ids=["velocity_covariance", "velocity_and_covariance"],
)
def test_velocity_covariance_accepts_a_nested_list_P(fn):
    P = random_spd(np.random.default_rng(6), 6, scale=1e-4)
    s = state_of(T_CO, P)
    s_list = ekf.EKFState(t=s.t, C=s.C, P=P.tolist())
    np.testing.assert_array_equal(np.asarray(fn(s_list, T_CDO, 0.5)), np.asarray(fn(s, T_CDO, 0.5)))


def test_velocity_and_covariance_equal_the_separate_functions():
    rng = np.random.default_rng(4)
    s = state_of(T_CO, random_spd(rng, 6, scale=1e-4))
    v, Sigma = control.velocity_and_covariance(s, T_CDO, 0.5)
    np.testing.assert_array_equal(
        np.asarray(v), np.asarray(control.pbvs_velocity_from_state(s, T_CDO, 0.5))
    )
    np.testing.assert_allclose(
        np.asarray(Sigma), np.asarray(velocity_covariance(s, T_CDO, 0.5)), rtol=1e-12, atol=0
    )


# --- saturate: ViSP's vpRobot::saturateVelocities --------------------------------------------

V_BOX = np.array([0.3, 0.3, 0.3, 1.0, 1.0, 1.0])


@SETTINGS
@given(v=_vec(-3.0, 3.0, 6))
def test_saturate_keeps_every_axis_inside_its_limit_and_the_twist_direction(v):
    out = np.asarray(jax.jit(control.saturate)(v, V_BOX), np.float64)
    assert np.all(np.abs(out) <= V_BOX * (1 + 1e-6))
    s = float(np.max(np.abs(v) / V_BOX))
    expected = v / max(s, 1.0)  # one factor for the whole twist, never more than 1
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-7)


def test_saturate_leaves_a_twist_inside_the_box_unchanged():
    v = np.array([0.1, -0.2, 0.05, 0.5, -0.9, 0.0], np.float32)
    assert np.array_equal(np.asarray(control.saturate(v, V_BOX)), v)


def test_saturate_scales_a_batch_twist_by_twist():
    v = np.array([[0.6, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0.5], [0, 0, 0.3, 2.0, 0, 0]], np.float32)
    out = np.asarray(jax.vmap(control.saturate, (0, None))(v, V_BOX))
    np.testing.assert_allclose(out, [v[0] / 2, v[1], v[2] / 2], rtol=1e-6)
    np.testing.assert_array_equal(out, np.asarray(control.saturate(v, V_BOX)))


def test_saturate_gives_zero_for_a_non_finite_twist_and_leaves_inf_limits_open():
    bad = np.array([np.nan, 0, 0, 0, 0, 0.1])
    assert np.array_equal(np.asarray(control.saturate(bad, V_BOX)), np.zeros(6))
    v = np.array([5.0, 0, 0, 0, 0, 2.0])
    out = np.asarray(control.saturate(v, [np.inf] * 3 + [1.0] * 3))
    np.testing.assert_allclose(out, v / 2)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
def test_saturate_refuses_a_limit_that_is_not_positive(bad):
    with pytest.raises(ValueError, match="v_max must be > 0"):
        control.saturate(np.ones(6), [0.3, 0.3, bad, 1.0, 1.0, 1.0])


@pytest.mark.parametrize(
    "v",
    [
        np.zeros(6),
        np.array([0.6, 0.0, 0.0, 0.0, 0.0, 0.0]),  # over the box, zeros elsewhere
        np.array([0.1, 0.0, 0.0, 0.0, 0.5, 0.0]),  # inside the box
    ],
)
def test_saturate_gradient_is_finite_and_equals_forward_mode_with_zero_entries(v):
    # A zero entry's untaken branch must not divide by a tiny number: -inf times a zero
    # cotangent would give NaN in reverse mode.
    f = lambda x: control.saturate(x, V_BOX)  # noqa: E731
    J_rev = np.asarray(jax.jacrev(f)(jnp.asarray(v, jnp.float32)))
    J_fwd = np.asarray(jax.jacfwd(f)(jnp.asarray(v, jnp.float32)))
    assert np.all(np.isfinite(J_rev))
    np.testing.assert_allclose(J_rev, J_fwd, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("v_max", [np.ones(3), np.ones((2, 6))])
def test_saturate_refuses_limits_that_do_not_match_the_twist(v_max):
    with pytest.raises(ValueError, match=r"^v_max must be a scalar or have shape \(6,\)"):
        control.saturate(np.ones(6), v_max)


def test_pbvs_gain_must_be_a_scalar():
    with pytest.raises(ValueError, match=r"^gain must be a scalar"):
        control.pbvs_velocity(T_CO, T_CDO, np.ones(2))


@pytest.mark.slow
@pytest.mark.parametrize("jacobian", control.VELOCITY_JACOBIANS)
def test_a_float64_gain_keeps_a_float32_filter_in_float32(jacobian):
    # The docstrings promise the state's dtype: a NumPy float64 gain (from a config) must not
    # promote the twist and Sigma_v to float64 with x64 enabled.
    state = ekf.init(jnp.asarray(T_CO, jnp.float32), jnp.asarray(prior_covariance(), jnp.float32))
    gain = np.float64(0.7)
    v, S = control.velocity_and_covariance(state, T_CDO, gain, jacobian=jacobian)
    assert v.dtype == jnp.float32 and S.dtype == jnp.float32
    assert control.pbvs_velocity_from_state(state, T_CDO, gain).dtype == jnp.float32


def test_saturate_names_v_max_when_it_holds_no_numbers():
    # Before, NumPy's own "could not convert string to float" came out, naming nothing.
    with pytest.raises(ValueError, match=r"^v_max must be a real number or an array of them"):
        control.saturate(np.ones(6), "fast")


def test_saturate_takes_a_traced_limit_unchecked():
    out = jax.jit(control.saturate)(jnp.array([0.6, 0, 0, 0, 0, 0]), jnp.float64(0.3))
    np.testing.assert_allclose(np.asarray(out), [0.3, 0, 0, 0, 0, 0])
