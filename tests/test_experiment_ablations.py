"""The ablations: ``main(["--quick", "--out", tmp])`` exits 0 and writes its JSON with the expected keys
and sane values. Quick sizes share the episode configuration of tests/test_evaluation.py (150
steps, chunks of 4); the experiments are split over files so the test workers share them out."""

import math
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from helpers import assert_rate, run_experiment  # noqa: E402

from experiments import ablations  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def abl(tmp_path_factory):
    return run_experiment(ablations, tmp_path_factory, "ablations", "ablations.json")


# Ablations


def test_ablations_exit_zero_with_the_five_parts(abl):
    rc, _, d = abl
    assert rc == 0
    assert set(d["results"]) == {"a_propagation", "b_gating", "c_slowdown", "d_init", "e_reinit"}


def test_ablation_e_runs_the_same_ekf_as_d_beside_the_recovering_one(abl):
    d, e = abl[2]["results"]["d_init"], abl[2]["results"]["e_reinit"]
    assert e["reinit_after"] == 15
    for cond in ("normal", "adverse"):
        assert e["ekf"][cond] == d["ekf"][cond]  # one run of ekf, the same trials and noise
        r = e["ekf-reinit"][cond]
        assert_rate(r, 5)
        assert r["not_converged"] == round(5 * (1 - r["converged"]))


def test_ablation_d_compares_plain_and_robust_initialisation_on_both_conditions(abl):
    d = abl[2]["results"]["d_init"]
    for m in ("ekf", "ekf-plain-init"):
        for cond in ("normal", "adverse"):
            e = d[m][cond]
            assert_rate(e, 5)
            lo, mid, hi = e["first_step_est_te_mm"]
            assert 0 <= lo <= mid <= hi
            over = e["first_step_est_te_over_30mm"]
            assert 5 * over == pytest.approx(round(5 * over))  # a fraction of the 5 trials
            # ... that agrees with the percentiles (rounded to 0.1 mm) of the same 5 errors.
            if hi < 29.9:
                assert over <= 0.2
            if mid < 29.9:
                assert over <= 0.4
            if mid > 30.1:
                assert over >= 0.6
            if lo > 30.1:
                assert over >= 0.8
            assert e["not_converged"] == round(5 * (1 - e["converged"]))
            run = e["longest_run_no_keypoint_used_median_not_converged"]
            assert (run is None) == (e["not_converged"] == 0)
    # The same trials and noise: the robust start is off by 30 mm no more often.
    for cond in ("normal", "adverse"):
        assert (
            d["ekf"][cond]["first_step_est_te_over_30mm"]
            <= d["ekf-plain-init"][cond]["first_step_est_te_over_30mm"]
        )


def test_longest_run_counts_consecutive_flags():
    flags = np.array([[1, 1, 0, 1, 1, 1, 0], [0, 0, 0, 0, 0, 0, 0]], bool)
    np.testing.assert_array_equal(ablations._longest_run(flags), [3, 0])


def test_ablation_a_nees_is_positive_and_finite_for_both_propagations(abl):
    nees = abl[2]["results"]["a_propagation"]["nees"]["normal"]
    for k in ("consistent", "paper"):
        assert nees[k]["steps"] > 0 and 0 < nees[k]["median"] < 1e6


def test_ablation_b_compares_gate_and_no_gate_on_both_conditions(abl):
    b = abl[2]["results"]["b_gating"]
    for m in ("ekf", "ekf-nogate"):
        for cond in ("normal", "adverse"):
            assert_rate(b[m][cond], 5)


def test_ablation_c_safety_measures_are_sane(abl):
    c = abl[2]["results"]["c_slowdown"]
    assert math.isfinite(c["threshold_nats"])
    for k in ("off", "on"):
        s = c[k]["safety"]
        assert s["episodes"] == 5
        clearance = [math.inf if x is None else x for x in s["min_clearance_mm_per_episode"]]
        assert len(clearance) == 5
        assert s["min_clearance_mm_min"] == pytest.approx(min(clearance)) and min(clearance) > 0
        near = [x < 1e3 * c["near_miss_m"] for x in clearance]
        assert s["near_miss_episodes"] == sum(near)
        assert s["collision_episodes"] == sum(x <= 0 for x in clearance)
        # Out of view: a step fraction over the episodes, not above the worst episode's, and
        # at most that counting the keypoints the desired view itself clips.
        assert (s["out_of_view_step_fraction"] > 0) == (s["out_of_view_episodes"] > 0)
        assert s["out_of_view_episodes"] <= s["episodes"]
        assert s["out_of_view_step_fraction"] <= s["out_of_view_fraction_per_episode_max"]
        assert (
            s["out_of_view_step_fraction"] <= s["out_of_view_step_fraction_incl_desired_clipping"]
        )
    assert c["off"]["safety"]["slowed_step_fraction_mean"] == 0
    assert c["on_twice_the_steps"]["steps"] == 2 * abl[2]["sizes"]["steps"]
    assert c["on_twice_the_steps"]["converged"] >= c["on"]["converged"]
    assert c["on"]["safety"]["slowed_step_fraction_mean"] > 0


def test_ablation_a_compares_the_propagations_at_equal_noise_per_step(abl):
    a = abl[2]["results"]["a_propagation"]
    eq = a["equal_noise"]
    assert eq["levels"] == [1.0]  # quick: the paper's own per-step noise
    assert math.isclose(eq["per_step_noise_mm"][0], 1e3 * 0.01 * math.sqrt(1 / 30), rel_tol=1e-9)
    # Equal noise per step: the paper's sigma^2 dt is the consistent filter's sigma^2 dt^2.
    dt = 1 / 30
    paper, consistent = eq["sigma_v"]["paper"]["1.0"], eq["sigma_v"]["consistent"]["1.0"]
    assert math.isclose(paper**2 * dt, consistent**2 * dt**2, rel_tol=1e-9)
    for cond in ("normal", "adverse"):
        assert_rate(eq["scores"]["consistent"]["1.0"][cond], 5)
    assert set(eq["best"]) == {"paper", "consistent"}
