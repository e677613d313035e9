"""Fig. 5, Fig. 6 and Fig. 7: ``main(["--quick", "--out", tmp])`` exits 0 and writes its JSON with
the expected keys and sane values. Quick sizes share the episode configuration of
tests/test_evaluation.py (150 steps, chunks of 4); the experiments are split over files so the
test workers share them out."""

import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from helpers import assert_picture, run_experiment  # noqa: E402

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
        assert_picture(fig5[1] / f)
    import matplotlib.image

    img = matplotlib.image.imread(fig5[1] / "fig5_images.png")
    assert img.shape[1] > 2 * img.shape[0]  # three panels side by side


# Fig. 7


def _by_value(r):
    return (r is None, r or 0.0)


def test_fig7_reports_pearson_per_episode_and_pooled(fig7):
    """Each condition's episodes are some of all's, with the same per-episode r; each
    summary of the per-episode r is that of its list."""
    rc, _, d = fig7
    assert rc == 0
    res = d["results"]
    assert res["all"]["episodes"] == 10
    for key in ("episodes", "steps", "steps_from_step_20"):
        assert res["all"][key] == res["normal"][key] + res["adverse"][key], key
    for suffix in ("", "_from_step_20"):
        both = res["normal"][f"per_episode_r{suffix}"] + res["adverse"][f"per_episode_r{suffix}"]
        assert sorted(res["all"][f"per_episode_r{suffix}"], key=_by_value) == sorted(
            both, key=_by_value
        )
        for k in ("all", "normal", "adverse"):
            s = res[k]
            assert len(s[f"per_episode_r{suffix}"]) == s["episodes"]
            rs = [r for r in s[f"per_episode_r{suffix}"] if r is not None]
            assert rs, (k, suffix)
            assert s[f"pearson_per_episode_median{suffix}"] == pytest.approx(np.median(rs))
            assert s[f"pearson_per_episode_mean{suffix}"] == pytest.approx(np.mean(rs))
            assert s[f"pearson_per_episode_min_max{suffix}"] == pytest.approx([min(rs), max(rs)])
            assert isinstance(s[f"pearson_pooled{suffix}"], float), (k, suffix)


def _weighted(values, n):
    values, n = np.asarray(values, float), np.asarray(n, float)
    return float(np.sum(values * n) / np.sum(n))


def test_fig7_calibration_over_time_averages_to_the_overall_calibration(fig7):
    d = fig7[2]
    assert d["chi2_6dof_95"] == pytest.approx(12.5916, abs=1e-3)
    steps = d["sizes"]["steps"]
    res = d["results"]
    for k in ("all", "normal", "adverse"):
        s, ot = res[k], res[k]["over_time"]
        m = len(ot["step"])
        assert m > 0
        for key in ("coverage_95", "nees_mean", "nees_band_lo", "nees_band_hi", "n"):
            assert len(ot[key]) == m, key
        assert min(ot["n"]) > 0 and max(ot["n"]) <= s["episodes"]
        assert np.all(np.diff(ot["step"]) > 0) and 0 <= ot["step"][0] and ot["step"][-1] < steps
        assert sum(ot["n"]) <= s["steps"]
        fractions = [ot[f"nees_mean_{w}_band_fraction"] for w in ("below", "in", "above")]
        assert sum(fractions) == pytest.approx(1.0, abs=1e-12)
        # The n-weighted per-step figures are the overall ones: same steps, same d2.
        assert _weighted(ot["coverage_95"], ot["n"]) == pytest.approx(s["coverage_95"], abs=1e-12)
        assert _weighted(ot["nees_mean"], ot["n"]) == pytest.approx(
            s["mahalanobis2_mean"], rel=1e-12
        )
    # Each step's episodes are the normal ones plus the adverse ones.
    n_all = dict(zip(res["all"]["over_time"]["step"], res["all"]["over_time"]["n"], strict=True))
    n_sum = {}
    for k in ("normal", "adverse"):
        for t, n in zip(res[k]["over_time"]["step"], res[k]["over_time"]["n"], strict=True):
            n_sum[t] = n_sum.get(t, 0) + n
    assert n_all == n_sum


def test_fig7_nees_band_is_the_chi_square_band_of_the_mean_of_n(fig7):
    chi2 = pytest.importorskip("scipy.stats").chi2

    for k in ("all", "normal", "adverse"):
        ot = fig7[2]["results"][k]["over_time"]
        n = np.asarray(ot["n"])
        np.testing.assert_allclose(ot["nees_band_lo"], chi2.ppf(0.025, 6 * n) / n, rtol=1e-9)
        np.testing.assert_allclose(ot["nees_band_hi"], chi2.ppf(0.975, 6 * n) / n, rtol=1e-9)
    # Beyond what the quick run reaches: 150 episodes (6n = 900 dof).
    lo, hi = fig7_uncertainty.nees_band(150)
    assert lo == pytest.approx(chi2.ppf(0.025, 900) / 150, rel=1e-9)
    assert hi == pytest.approx(chi2.ppf(0.975, 900) / 150, rel=1e-9)


def test_fig7_reports_r_from_step_20_beside_r_over_all_steps(fig7):
    s = fig7[2]["results"]["all"]
    assert fig7[2]["r_from_step"] == fig7_uncertainty.R_FROM_STEP == 20
    assert len(s["per_episode_r_from_step_20"]) == s["episodes"]
    assert 0 < s["steps_from_step_20"] < s["steps"]
    assert s["pearson_pooled_from_step_20"] != s["pearson_pooled"]


def _toy_episodes():
    """Three episodes (60, 45, 30 steps active of 60): predicted and actual error share a decay
    over the first 20 steps, then the actual error moves against the prediction; one active
    step has no d2, and the inactive steps carry large d2 that must not count."""
    rng = np.random.default_rng(0)
    B, T = 3, 60
    t = np.arange(T)
    use = t[None, :] < np.array([60, 45, 30])[:, None]
    unc = np.exp(-t / 4.0)[None, :] * (1 + 0.05 * rng.standard_normal((B, T)))
    err = unc * (1 + 0.05 * rng.standard_normal((B, T)))
    late = t >= 20
    unc[:, late] = 1e-3 * (1 + 0.5 * rng.standard_normal((B, late.sum())) ** 2)
    err[:, late] = 1e-6 / unc[:, late] * (1 + 0.05 * rng.standard_normal((B, late.sum())))
    d2 = rng.chisquare(6, (B, T))
    d2[~use] = 1e6
    d2[1, 10] = np.nan
    return unc, err, d2, use


def test_fig7_r_from_step_20_uses_only_the_later_steps():
    unc, err, d2, use = _toy_episodes()
    s = fig7_uncertainty._stats(unc, err, d2, use, 12.5916)
    lengths = use.sum(1)
    for i, L in enumerate(lengths):
        want = np.corrcoef(unc[i, 20:L], err[i, 20:L])[0, 1]
        assert s["per_episode_r_from_step_20"][i] == pytest.approx(want, abs=1e-12)
        assert s["per_episode_r"][i] > 0.9 > 0 > want  # the shared decay makes r
    late = use & (np.arange(use.shape[1]) >= 20)
    pooled = np.corrcoef(unc[late], err[late])[0, 1]
    assert s["pearson_pooled_from_step_20"] == pytest.approx(pooled, abs=1e-12)
    assert s["steps_from_step_20"] == int(late.sum())
    assert s["pearson_per_episode_median_from_step_20"] == pytest.approx(
        np.median(s["per_episode_r_from_step_20"]), abs=1e-12
    )


def test_fig7_over_time_counts_the_active_episodes_with_a_d2():
    unc, err, d2, use = _toy_episodes()
    q95 = 12.5916
    s = fig7_uncertainty._stats(unc, err, d2, use, q95)
    ot = s["over_time"]
    assert ot["step"] == list(range(60))
    ok = use & np.isfinite(d2)
    np.testing.assert_array_equal(ot["n"], ok.sum(0))
    assert ot["n"][10] == 2 and ot["n"][40] == 2 and ot["n"][50] == 1
    for t in (0, 10, 40, 59):
        sel = d2[ok[:, t], t]
        assert ot["coverage_95"][t] == pytest.approx(np.mean(sel < q95), abs=1e-12)
        assert ot["nees_mean"][t] == pytest.approx(np.mean(sel), rel=1e-12)
    assert _weighted(ot["coverage_95"], ot["n"]) == pytest.approx(s["coverage_95"], abs=1e-12)
    assert _weighted(ot["nees_mean"], ot["n"]) == pytest.approx(s["mahalanobis2_mean"], rel=1e-12)
    assert max(ot["nees_mean"]) < 100  # no inactive step's d2


@pytest.fixture(scope="module")
def fig6(tmp_path_factory):
    return run_experiment(fig6_trajectories, tmp_path_factory, "fig6", "fig6.json")


def test_fig6_has_the_papers_four_parts_with_every_method_and_its_figure(fig6):
    rc, out, d = fig6
    assert rc == 0
    assert list(d["parts"]) == ["cat", "gear", "pipe", "connector"]
    for runs in d["parts"].values():
        assert list(runs) == ["ibvs", "pbvs", "ekf"]
    assert_picture(out / "fig6.png")


def test_fig6_pose_based_paths_follow_the_straight_line_closer_than_ibvs(fig6):
    # PBVS's law moves the camera centre along the straight line to the goal; IBVS's does not.
    for part, runs in fig6[2]["parts"].items():
        dev = {m: r["max_deviation_from_straight_line_mm"] for m, r in runs.items()}
        assert dev["ekf"] < dev["ibvs"] and dev["pbvs"] < dev["ibvs"], (part, dev)
        assert dev["ekf"] < 5.0, (part, dev)
