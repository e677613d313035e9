"""Each experiment's ``main(["--quick", "--out", tmp])`` exits 0 and writes its JSON with the
expected keys and sane values. Quick sizes share the episode configuration of
tests/test_evaluation.py (150 steps, chunks of 4), so each method compiles once per process."""

import json
import math
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from experiments import _common, ablations, fig5_episode, fig7_uncertainty, table1_synthetic  # noqa: E402


def _run(module, tmp_path_factory, name):
    out = tmp_path_factory.mktemp(name)
    rc = module.main(["--quick", "--out", str(out)])
    return rc, out


@pytest.fixture(scope="module")
def table1(tmp_path_factory):
    rc, out = _run(table1_synthetic, tmp_path_factory, "table1")
    return rc, out, json.loads((out / "table1.json").read_text())


@pytest.fixture(scope="module")
def fig5(tmp_path_factory):
    rc, out = _run(fig5_episode, tmp_path_factory, "fig5")
    return rc, out, json.loads((out / "fig5.json").read_text())


@pytest.fixture(scope="module")
def fig7(tmp_path_factory):
    rc, out = _run(fig7_uncertainty, tmp_path_factory, "fig7")
    return rc, out, json.loads((out / "fig7.json").read_text())


@pytest.fixture(scope="module")
def abl(tmp_path_factory):
    rc, out = _run(ablations, tmp_path_factory, "ablations")
    return rc, out, json.loads((out / "ablations.json").read_text())


# Table I


def test_table1_exits_zero_with_every_method_and_condition(table1):
    rc, _, s = table1
    assert rc == 0
    assert set(s["results"]) == {"normal", "adverse"}
    for cond in ("normal", "adverse"):
        assert set(s["results"][cond]) == {"ibvs", "pbvs", "ekf"}


def test_table1_sr_lies_in_its_wilson_interval(table1):
    for res in table1[2]["results"].values():
        for e in res.values():
            assert e["n_trials"] == 5
            assert e["sr_ci"][0] <= e["sr"] <= e["sr_ci"][1]


def test_table1_carries_the_papers_numbers_with_their_source(table1):
    paper = table1[2]["paper"]
    assert "Table I" in paper["source"]
    assert paper["adverse"]["ekf"]["sr"] == pytest.approx(0.8261)


def test_table1_errors_are_millimetres_and_degrees_scale(table1):
    e = table1[2]["results"]["normal"]["ekf"]
    assert e["sr"] > 0
    assert 0 < e["te_mean"] < 0.02 and 0 <= e["re_mean"] < math.radians(5)
    assert (table1[1] / "table1_sr.png").stat().st_size > 1000


def test_table1_network_detector_is_refused_until_issue_5(capsys):
    assert table1_synthetic.main(["--detector", "network", "--quick"]) == 2
    assert "needs keypoint_net weights (issue 5)" in capsys.readouterr().err


# Fig. 5


def test_fig5_records_one_episode_per_method(fig5):
    rc, _, d = fig5
    assert rc == 0
    assert set(d["methods"]) == {"ibvs", "pbvs", "ekf"}
    for r in d["methods"].values():
        assert len(r["series"]["te_mm"]) == len(r["series"]["t_s"]) == max(r["steps"], 1)
        assert np.asarray(r["series"]["v"]).shape[1] == 6


def test_fig5_ekf_reduces_the_pose_error(fig5):
    d = fig5[2]
    r = d["methods"]["ekf"]
    assert r["te_final_mm"] < 0.1 * d["initial_te_mm"]
    assert r["lr"] >= 0.9


def test_fig5_says_the_image_panels_need_the_renderer(fig5):
    assert "renderer" in fig5[2]["image_panels"]
    for f in fig5[2]["figures"]:
        assert (fig5[1] / f).stat().st_size > 1000


# Fig. 7


def test_fig7_reports_pearson_per_episode_and_pooled(fig7):
    rc, _, d = fig7
    assert rc == 0
    res = d["results"]["all"]
    assert res["episodes"] == 10
    rs = [r for r in res["per_episode_r"] if r is not None]
    assert rs and all(-1 <= r <= 1 for r in rs)
    assert -1 <= res["pearson_pooled"] <= 1


def test_fig7_coverage_is_a_fraction_of_active_steps(fig7):
    d = fig7[2]
    assert d["chi2_6dof_95"] == pytest.approx(12.5916, abs=1e-3)
    for k in ("all", "normal", "adverse"):
        assert 0.0 <= d["results"][k]["coverage_95"] <= 1.0
        assert d["results"][k]["steps"] > 0


# Ablations


def test_ablations_exit_zero_with_the_three_parts(abl):
    rc, _, d = abl
    assert rc == 0
    assert set(d["results"]) == {"a_propagation", "b_gating", "c_slowdown"}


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
    assert c["on"]["safety"]["slowed_step_fraction_mean"] > 0


# Helpers


def test_chi2_quantile_matches_known_values():
    assert _common.chi2_quantile(0.95, 6) == pytest.approx(12.5916, abs=1e-4)
    assert _common.chi2_quantile(0.5, 2) == pytest.approx(2 * math.log(2), abs=1e-9)


def test_box_clearance_is_zero_inside_and_the_gap_outside():
    centre = np.zeros((1, 3))
    half = np.full((1, 3), 0.01)
    C = np.eye(3)[None]
    valid = np.ones(1, bool)
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.05], [0.02, 0.02, 0.0]])
    d = _common.box_clearance(pts, centre, half, C, valid)
    np.testing.assert_allclose(d, [0.0, 0.04, math.sqrt(2) * 0.01], atol=1e-12)
    assert np.isinf(_common.box_clearance(pts, centre, half, C, ~valid)).all()
