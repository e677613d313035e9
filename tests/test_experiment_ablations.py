"""The ablations: ``main(["--quick", "--out", tmp])`` exits 0 and writes its JSON with the expected keys
and sane values. Quick sizes share the episode configuration of tests/test_evaluation.py (150
steps, chunks of 4); the experiments are split over files so the test workers share them out."""

import math
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from helpers import run_experiment  # noqa: E402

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
        assert 0 <= r["sr"] <= 1 and r["n_trials"] == 5 and 0 <= r["not_converged"] <= 5


def test_ablation_d_compares_plain_and_robust_initialisation_on_both_conditions(abl):
    d = abl[2]["results"]["d_init"]
    for m in ("ekf", "ekf-plain-init"):
        for cond in ("normal", "adverse"):
            e = d[m][cond]
            assert 0 <= e["sr"] <= 1 and e["n_trials"] == 5
            lo, mid, hi = e["first_step_est_te_mm"]
            assert 0 <= lo <= mid <= hi
            assert 0 <= e["first_step_est_te_over_30mm"] <= 1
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
            assert 0 <= b[m][cond]["sr"] <= 1


def test_ablation_c_safety_measures_are_sane(abl):
    c = abl[2]["results"]["c_slowdown"]
    assert math.isfinite(c["threshold_nats"])
    for k in ("off", "on"):
        s = c[k]["safety"]
        assert s["episodes"] == 5
        assert s["min_clearance_mm_min"] >= 0
        assert 0 <= s["out_of_view_step_fraction"] <= 1
        assert 0 <= s["near_miss_episodes"] <= s["episodes"]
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
        r = eq["scores"]["consistent"]["1.0"][cond]
        assert r["n_trials"] == 5 and 0 <= r["sr"] <= 1
    assert set(eq["best"]) == {"paper", "consistent"}
