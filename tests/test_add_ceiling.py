"""keypoint_net.evaluate.add_ceiling and experiments/add_ceiling.py: the ADD-0.1d that exact
keypoints plus Gaussian pixel noise allow on the renders' camera and workspace."""

import dataclasses
import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from helpers import assert_picture, run_experiment  # noqa: E402

from experiments import add_ceiling as experiment  # noqa: E402
from jaxvs import objects  # noqa: E402
from keypoint_net import evaluate, render  # noqa: E402

COUNT = 60
SIGMAS = (1e-3, 1.0, 8.0)


@pytest.fixture(scope="module")
def gear():
    return evaluate.add_ceiling(objects.get("gear"), sigmas_px=SIGMAS, count=COUNT, seed=3)


@pytest.mark.slow
def test_exact_keypoints_recover_every_pose(gear):
    assert gear["add_01d"][0] == 1.0
    assert gear["proj2d_5px"][0] == 1.0
    assert gear["add_median_mm"][0] < 0.05  # float32 PnP on exact projections


def test_the_ceiling_falls_as_the_keypoint_noise_grows(gear):
    add = gear["add_01d"]
    assert add[0] > add[1] > add[2]
    assert gear["add_median_mm"][0] < gear["add_median_mm"][1] < gear["add_median_mm"][2]


def test_twice_the_image_at_twice_the_noise_is_the_same_ceiling(gear):
    cfg = dataclasses.replace(render.DEFAULT, height=480, width=640)
    big = evaluate.add_ceiling(objects.get("gear"), cfg, [2 * s for s in SIGMAS], COUNT, seed=3)
    assert big["image"] == [480, 640] and gear["image"] == [240, 320]
    assert big["K"][0][0] == pytest.approx(2 * gear["K"][0][0], rel=1e-9)
    # Pinhole scaling with the same poses and noise draws: only the noise's angle counts.
    for a, b in zip(big["add_01d"], gear["add_01d"], strict=True):
        assert a == pytest.approx(b, abs=1.5 / COUNT)


def test_nearer_poses_are_scored_more_accurately(gear):
    near, _, far = gear["by_distance"]["add_01d"][2]
    assert near > far


def test_the_distance_bins_partition_the_poses(gear):
    bins = gear["by_distance"]
    assert bins["edges_m"] == [0.1, 0.2, 0.3, 0.45]
    assert sum(bins["count"]) == gear["count"] == COUNT
    assert len(bins["add_01d"]) == len(SIGMAS)


@pytest.mark.slow
def test_a_symmetric_part_is_scored_by_add_s():
    sym = dataclasses.replace(objects.get("pipe"), symmetric=True)
    r = evaluate.add_ceiling(sym, sigmas_px=(1.0,), count=8)
    assert r["add_metric"] == "add-s"


@pytest.mark.parametrize(
    "kwargs, name",
    [({"sigmas_px": (1.0, 0.0)}, "sigmas_px"), ({"sigmas_px": ()}, "sigmas_px"),
     ({"count": 0}, "count")],
)  # fmt: skip
def test_bad_arguments_are_errors_naming_them(kwargs, name):
    with pytest.raises(ValueError, match=name):
        evaluate.add_ceiling(objects.get("gear"), **kwargs)


def test_the_quick_experiment_writes_curves_and_a_figure(tmp_path_factory):
    rc, out, d = run_experiment(experiment, tmp_path_factory, "add_ceiling", "add_ceiling.json")
    assert rc == 0
    assert d["quick"] and d["sigma_px"] == list(experiment.SIGMAS_QUICK)
    gear = d["parts"]["gear"]
    assert set(gear["ceiling"]) == set(experiment.RESOLUTIONS)
    for cur in gear["ceiling"].values():
        assert len(cur["add_01d"]) == len(d["sigma_px"]) and cur["count"] == d["count"]
        for x in cur["add_01d"]:  # a fraction of the poses
            assert x * cur["count"] == pytest.approx(round(x * cur["count"]))
        assert cur["add_01d"][0] >= cur["add_01d"][-1]  # more noise, no better a ceiling
    assert gear["shipped"]["kp_err_median_px"] > 0  # the manifest's measured row
    assert_picture(out / "add_ceiling.png")
