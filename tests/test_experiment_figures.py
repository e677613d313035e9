"""Fig. 5 and Fig. 7: ``main(["--quick", "--out", tmp])`` exits 0 and writes its JSON with the expected keys
and sane values. Quick sizes share the episode configuration of tests/test_evaluation.py (150
steps, chunks of 4); the experiments are split over files so the test workers share them out."""

import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from helpers import run_experiment  # noqa: E402

from experiments import fig5_episode, fig6_trajectories, fig7_uncertainty  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def fig5(tmp_path_factory):
    return run_experiment(fig5_episode, tmp_path_factory, "fig5", "fig5.json")


@pytest.fixture(scope="module")
def fig7(tmp_path_factory):
    return run_experiment(fig7_uncertainty, tmp_path_factory, "fig7", "fig7.json")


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


def test_fig5_writes_the_rendered_image_panels_and_plots(fig5):
    assert "fig5_images.png" in fig5[2]["figures"]
    for f in fig5[2]["figures"]:
        assert (fig5[1] / f).stat().st_size > 1000
    import matplotlib.image

    img = matplotlib.image.imread(fig5[1] / "fig5_images.png")
    assert img.shape[1] > 2 * img.shape[0]  # three panels side by side
    assert img[..., :3].std() > 0.05  # a picture, not a blank canvas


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


@pytest.fixture(scope="module")
def fig6(tmp_path_factory):
    return run_experiment(fig6_trajectories, tmp_path_factory, "fig6", "fig6.json")


def test_fig6_has_the_papers_four_parts_with_every_method_and_its_figure(fig6):
    rc, out, d = fig6
    assert rc == 0
    assert list(d["parts"]) == ["cat", "gear", "pipe", "connector"]
    for runs in d["parts"].values():
        assert list(runs) == ["ibvs", "pbvs", "ekf"]
    assert (out / "fig6.png").stat().st_size > 10_000


def test_fig6_pose_based_paths_follow_the_straight_line_closer_than_ibvs(fig6):
    # PBVS's law moves the camera centre along the straight line to the goal; IBVS's does not.
    for part, runs in fig6[2]["parts"].items():
        dev = {m: r["max_deviation_from_straight_line_mm"] for m, r in runs.items()}
        assert dev["ekf"] < dev["ibvs"] and dev["pbvs"] < dev["ibvs"], (part, dev)
        assert dev["ekf"] < 5.0, (part, dev)
