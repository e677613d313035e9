"""Table I (synthetic) and the experiments' helpers: ``main(["--quick", "--out", tmp])`` exits 0 and writes its JSON with the expected keys
and sane values. Quick sizes share the episode configuration of tests/test_evaluation.py (150
steps, chunks of 4); the experiments are split over files so the test workers share them out."""

import json
import math
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from helpers import run_experiment  # noqa: E402

from experiments import _common, table1_synthetic  # noqa: E402


@pytest.fixture(scope="module")
def table1(tmp_path_factory):
    return run_experiment(table1_synthetic, tmp_path_factory, "table1", "table1.json")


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


def test_table1_with_the_network_detector_runs_the_rendered_loop(tmp_path):
    args = ["--detector", "network", "--quick", "--trials", "1", "--steps", "4"]
    assert table1_synthetic.main([*args, "--out", str(tmp_path)]) == 0
    out = json.loads((tmp_path / "table1_network.json").read_text())
    assert out["detector"].startswith("network")
    assert out["sizes"]["steps"] == 4 and out["sizes"]["trials_per_object_and_condition"] == 1
    for cond in ("normal", "adverse"):
        assert set(out["results"][cond]) == {"ibvs", "pbvs", "ekf"}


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
