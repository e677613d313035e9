"""experiments/pnp_weighting.py: PnP variants on the shipped networks' keypoints."""

import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from helpers import assert_picture, run_experiment  # noqa: E402

from experiments import pnp_weighting as experiment  # noqa: E402
from keypoint_net import evaluate, pipeline, render, voting, weights  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    return run_experiment(experiment, tmp_path_factory, "pnp_weighting", "pnp_weighting.json")


def test_quick_run_writes_every_variant_and_the_figure(quick):
    rc, out, res = quick
    assert rc == 0
    assert_picture(out / "pnp_weighting.png")
    gear = res["parts"]["gear"]
    assert set(gear["variants"]) == set(experiment.VARIANTS)
    for v in gear["variants"].values():
        assert 0.0 <= v["add_01d"] <= v["pnp_ok_rate"] <= 1.0
        assert 0.0 <= v["keypoints_used"] <= 1.0


def test_the_network_variant_is_eval_keypoints_own_pose(quick):
    _, _, res = quick
    gear = res["parts"]["gear"]
    w = weights.load("gear")
    rc = w.info["render"]
    cfg = render.RenderConfig.from_dict(rc)
    ds = pipeline.dataset("gear", gear["eval_seed"], res["count"], cfg, occlude=False)
    ref = evaluate.evaluate(w, ds, weights.object_model(w, "gear"))
    for k in ("add_01d", "proj2d_5px", "pnp_ok_rate"):
        assert gear["variants"]["network"][k] == ref[k]
        assert gear["variants"]["isotropic"][k] == ref["isotropic"][k]
    assert gear["kp_err_median_px"] == pytest.approx(ref["kp_err_median_px"], rel=1e-6)


def test_the_oracle_keeps_only_keypoints_under_its_cap(quick):
    _, _, res = quick
    oracle = res["parts"]["gear"]["variants"]["oracle"]
    assert oracle["kp_err_median_px"] is None or oracle["kp_err_median_px"] < res["oracle_px"]
    assert oracle["keypoints_used"] <= res["parts"]["gear"]["variants"]["network"]["keypoints_used"]


def test_isotropic_covariances_keep_each_images_scale_and_drop_the_relative_weights():
    cov = np.array([[np.diag([1.0, 3.0]), np.diag([5.0, 7.0]), np.eye(2) * 1e6]])  # (1, 3, 2, 2)
    kps = voting.Keypoints(
        uv=np.zeros((1, 3, 2)), cov=cov, ok=np.array([[True, True, False]]),
        detected=np.array([True]), n_foreground=np.array([100]), inlier_ratio=np.ones((1, 3)),
    )  # fmt: skip
    iso = evaluate.isotropic_covariances(kps)
    np.testing.assert_allclose(iso[0, 0], 4.0 * np.eye(2))  # mean of 1, 3, 5, 7; not the 1e6
    np.testing.assert_array_equal(iso[0, 0], iso[0, 1])
