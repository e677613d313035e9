"""Specification of the second stage: training on zoom-in crops (keypoint_net.train.Zoom),
checkpoints that carry a run over to another machine, and keypoint_net.zoom's figures."""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from keypoint_net import crop, data, model, render, train, voting, weights, zoom  # noqa: E402

TINY = model.ModelConfig(widths=(8, 8, 16, 16, 16))
CFG = render.RenderConfig(height=48, width=64, distance=(0.12, 0.2))
CROP = crop.CropConfig(size=32, fill=0.75, levels=2)
ZOOM = train.Zoom(crop=CROP)
TC = train.TrainConfig(steps=12, batch_size=4, lr=3e-3, warmup=2, log_every=1, ckpt_every=10**9,
                       zoom=ZOOM)  # fmt: skip


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("kpz") / "ds"
    data.generate(out, "gear", 6, 0, CFG, shard_size=6, workers=0, progress=False)
    ds = data.load(out)
    obj = data.part("gear")
    return ds, obj, zoom.true_windows(ds.T_co, obj, ds.K)


def test_true_windows_centre_on_the_parts_centre_keypoint(tiny):
    ds, obj, (centre, radius) = tiny
    np.testing.assert_allclose(centre, ds.keypoints[:, -1], atol=1e-3)
    # the part's keypoints lie within its window sphere's image radius (about: perspective)
    spread = np.linalg.norm(ds.keypoints - ds.keypoints[:, -1:], axis=-1).max(-1)
    assert np.all(spread < 1.3 * radius) and np.all(radius > 0)


@pytest.mark.slow
def test_zoom_crops_move_keypoints_and_mask_with_the_window(tiny):
    ds, _, (centre, radius) = tiny
    quiet = train.Zoom(crop=CROP, sigma_centre=0.0, sigma_scale=0.0)
    x, m, k = train.zoom_crops(jax.random.PRNGKey(0), jnp.asarray(ds.rgb), jnp.asarray(ds.mask),
                               jnp.asarray(ds.keypoints), jnp.asarray(centre),
                               jnp.asarray(radius), quiet)  # fmt: skip
    assert x.shape == (6, 32, 32, 3) and x.dtype == jnp.uint8 and m.shape == (6, 32, 32)
    # unjittered, the centre keypoint sits at the crop's centre pixel
    np.testing.assert_allclose(np.asarray(k[:, -1]), 15.5, atol=1e-3)
    # and the part's mask covers it
    assert np.asarray(m)[:, 15:17, 15:17].mean() > 0.5
    # with jitter the centre moves, by about sigma_centre of the radius
    xj, _, kj = train.zoom_crops(jax.random.PRNGKey(1), jnp.asarray(ds.rgb), jnp.asarray(ds.mask),
                                 jnp.asarray(ds.keypoints), jnp.asarray(centre),
                                 jnp.asarray(radius), ZOOM)  # fmt: skip
    assert not np.allclose(np.asarray(kj[:, -1]), 15.5, atol=0.1)


@pytest.fixture(scope="module")
def trained(tiny, tmp_path_factory):
    ds, _, wins = tiny
    a, b = tmp_path_factory.mktemp("za"), tmp_path_factory.mktemp("zb")
    _, first = train.train(ds, a, TC, TINY, progress=False, until=6, windows=wins)
    # carried to "another machine": a half-precision export, resumed in an empty folder
    like = train.init_state(model.init(jax.random.PRNGKey(0), TINY, (32, 32)),
                            train.make_optimizer(TC))  # fmt: skip
    state, _ = train.load_checkpoint(a / "checkpoint.msgpack", like)
    exported = a / "gear.ckpt"  # the optimiser and clock; the parameters ride in the weights
    record = train.run_record(TC, ds.meta["seed"])
    train.save_checkpoint(exported, state, record, jnp.bfloat16, with_params=False)
    params, second = train.train(ds, b, TC, TINY, progress=False, windows=wins,
                                 resume_from=exported, init_params=state.params)  # fmt: skip
    return params, first, second, exported, a


@pytest.mark.slow
def test_zoom_training_reduces_the_loss_on_crops(trained):
    params, first, second, _, _ = trained
    losses = np.array([row[1] for row in first + second])
    assert losses[-3:].mean() < 0.8 * losses[:3].mean()
    out = model.apply(params, jnp.zeros((1, 32, 32, 3), jnp.uint8), TINY)
    assert out.seg.shape == (1, 32, 32)  # a network of the crop's size


@pytest.mark.slow
def test_a_resumed_run_continues_the_steps_and_the_clock(trained):
    _, first, second, exported, a = trained
    assert [row[0] for row in first] == list(range(1, 7))
    assert [row[0] for row in second] == list(range(7, 13))
    full = (a / "checkpoint.msgpack").stat().st_size
    assert exported.stat().st_size < 0.4 * full  # two of three trees, at half precision


@pytest.mark.slow
def test_a_checkpoint_of_other_settings_is_refused_naming_them(tiny, trained, tmp_path):
    ds, _, wins = tiny
    _, _, _, exported, _ = trained
    other = dataclasses.replace(TC, seed=3)
    like = train.init_state(model.init(jax.random.PRNGKey(0), TINY, (32, 32)),
                            train.make_optimizer(TC))  # fmt: skip
    with pytest.raises(ValueError, match="other settings.*seed"):
        train.train(ds, tmp_path, other, TINY, progress=False, windows=wins, resume_from=exported,
                    init_params=like.params)  # fmt: skip


@pytest.mark.slow
def test_a_checkpoint_without_parameters_needs_them(tiny, trained, tmp_path):
    ds, _, wins = tiny
    _, _, _, exported, _ = trained
    with pytest.raises(ValueError, match="holds no parameters"):
        train.train(ds, tmp_path, TC, TINY, progress=False, windows=wins, resume_from=exported)


def test_zoom_needs_the_windows(tiny, tmp_path):
    ds, _, _ = tiny
    with pytest.raises(ValueError, match="windows"):
        train.train(ds, tmp_path, TC, TINY, progress=False)
    with pytest.raises(ValueError, match="windows must be"):
        train.train(ds, tmp_path, TC, TINY, progress=False, windows=(np.zeros((6, 2)), np.ones(5)))
    with pytest.raises(ValueError, match="crop and zoom"):
        train.TrainConfig(crop=(16, 16), zoom=ZOOM)


@pytest.mark.slow
def test_second_stage_keypoints_come_back_in_image_pixels(tiny, trained, tmp_path):
    ds, obj, _ = tiny
    params, *_ = trained
    info = {"zoom": {"crop": dataclasses.asdict(CROP)}}
    path = weights.save(tmp_path / "w.npz", params, TINY, voting.DEFAULT, 1.0, ds.K, (48, 64), info)
    w = weights.load(path)
    assert zoom.is_zoom(w) and zoom.crop_config(w) == CROP
    wins = zoom.windows_from_poses(ds.T_co, obj, ds.K, CROP)
    kps = zoom.predict(w, ds.rgb, wins, batch=4)
    assert kps.uv.shape == (6, 9, 2) and np.all(np.isfinite(kps.uv))
    # a window that is not usable gives no keypoints
    bad = crop.Crop(A=wins.A, ok=np.zeros(6, bool))
    assert not zoom.predict(w, ds.rgb, bad, batch=4).ok.any()
    res = zoom.evaluate(w, ds, obj)
    assert set(res) >= {"true", "prior", "n_images"} and res["n_images"] == 6


def test_gross_errors_count_far_keypoints_of_otherwise_accurate_images():
    truth = np.zeros((2, 5, 2))
    uv = truth.copy()
    uv[0, :, 0] = [0.5, 0.5, 0.5, 0.5, 30.0]  # accurate image, one keypoint on the wrong tooth
    uv[1, :, 0] = [5.0, 6.0, 7.0, 8.0, 30.0]  # an inaccurate image: not a gross error
    kps = voting.Keypoints(uv=uv, cov=np.broadcast_to(np.eye(2), (2, 5, 2, 2)),
                           ok=np.ones((2, 5), bool), detected=np.ones(2, bool),
                           n_foreground=np.ones(2, int), inlier_ratio=np.ones((2, 5)))  # fmt: skip
    e = zoom.errors(kps, truth)
    assert e["gross_rate"] == pytest.approx(1 / 10)
    assert e["median_px"] == pytest.approx(np.median(uv[..., 0]))


def test_a_full_frame_network_is_not_a_second_stage(tmp_path):
    params = model.init(jax.random.PRNGKey(0), TINY, (16, 16))
    path = weights.save(
        tmp_path / "f.npz", params, TINY, voting.DEFAULT, 1.0, np.eye(3), (16, 16), {}
    )
    w = weights.load(path)
    assert not zoom.is_zoom(w)
    with pytest.raises(ValueError, match="not a second stage"):
        zoom.crop_config(w)


@pytest.mark.slow
def test_install_ships_weights_checkpoint_and_the_learning_curve(tiny, trained, tmp_path):
    import json

    from keypoint_net import train_zoom

    ds, _, _ = tiny
    params, _, _, exported, _ = trained
    run = tmp_path / "run" / "gear"
    run.mkdir(parents=True)
    info = {"zoom": {"crop": dataclasses.asdict(CROP)}, "steps_total": 12}
    weights.save(run / "gear_zoom.npz", params, TINY, voting.DEFAULT, 1.0, ds.K, (48, 64), info)
    (run / "gear.ckpt").write_bytes(exported.read_bytes())
    fig = {"median_px": 3.0}
    curve = [{"steps_total": 6}, {"steps_total": 12}]
    summ = {"gear": {"metrics": {"normal": {"prior": fig}, "occluded": {"prior": fig}},
                     "cov_scale": 1.0, "info": info, "curve": curve}}  # fmt: skip
    (run / "summary_zoom.json").write_text(json.dumps(summ))
    ship = tmp_path / "ship"
    rows = train_zoom.install(tmp_path / "run", directory=ship)
    assert rows == ["gear: 12 steps, normal prior: median 3.00 px, occluded prior: median 3.00 px"]
    man = json.loads((ship / "manifest.json").read_text())
    assert man["gear"]["curve"] == curve and man["gear"]["checkpoint"] == "gear.ckpt"
    assert zoom.is_zoom(weights.load(ship / "gear_zoom.npz")) and (ship / "gear.ckpt").is_file()
    with pytest.raises(FileNotFoundError, match="no summary entry"):
        train_zoom.install(tmp_path / "run", ["pipe"], directory=ship)
    # A run trained without held-out figures gets them from an evaluation of its weights.
    summ["gear"]["metrics"] = {}
    (run / "summary_zoom.json").write_text(json.dumps(summ))
    ev = {"gear": {"steps_total": 12, "normal": {"prior": {"median_px": 2.0}},
                   "occluded": {"prior": {"median_px": 4.0}, "first_stage": {"median_px": 9.0}}}}  # fmt: skip
    rows = train_zoom.install(tmp_path / "run", directory=ship, evaluation=ev, evaluated_on="cpu")
    assert rows == ["gear: 12 steps, normal prior: median 2.00 px, occluded prior: median 4.00 px"]
    man = json.loads((ship / "manifest.json").read_text())
    assert man["gear"]["metrics"]["occluded"]["prior"]["median_px"] == 4.0
    assert man["gear"]["curve"][0] == {"steps_total": 6}
    assert man["gear"]["curve"][-1] == {
        "steps_total": 12, "normal_prior_median_px": 2.0, "occluded_prior_median_px": 4.0,
        "occluded_first_stage_median_px": 9.0, "evaluated_on": "cpu",
    }  # fmt: skip
    # A later run's curve that lacks a point already shipped keeps it.
    summ["gear"]["curve"] = [{"steps_total": 6}, {"steps_total": 12}, {"steps_total": 20}]
    summ["gear"]["info"] = {**info, "steps_total": 20}
    (run / "summary_zoom.json").write_text(json.dumps(summ))
    train_zoom.install(tmp_path / "run", directory=ship)
    man = json.loads((ship / "manifest.json").read_text())
    assert [p["steps_total"] for p in man["gear"]["curve"]] == [6, 12, 20]
    assert man["gear"]["curve"][1]["evaluated_on"] == "cpu"
    ev["gear"]["steps_total"] = 11
    with pytest.raises(ValueError, match="at 11 steps"):
        train_zoom.install(tmp_path / "run", directory=ship, evaluation=ev)


def test_the_learning_curve_takes_the_evaluated_points_by_steps(tmp_path):
    import json

    from keypoint_net import train_zoom

    man = {
        "gear": {"curve": [
            {"steps_total": 12, "normal_prior_median_px": 5.0, "normal_first_stage_median_px": 9.0},
            {"steps_total": 3, "normal_prior_median_px": 20.0},
            {"steps_total": 7},  # trained, not evaluated
        ]},
        "pipe": {"curve": [{"steps_total": 4}]},
    }  # fmt: skip
    pts = train_zoom.curve_points(man)
    assert list(pts) == ["gear"]
    np.testing.assert_array_equal(pts["gear"][0], [3, 12])
    np.testing.assert_array_equal(pts["gear"][1], [20.0, 5.0])
    assert train_zoom.curve_points(man, "normal", "first_stage")["gear"][1].tolist() == [9.0]
    assert train_zoom.curve_points(man, "occluded") == {}
    path = tmp_path / "manifest.json"
    path.write_text(json.dumps(man))
    train_zoom.plot_curve(path, tmp_path / "curve.png")
    assert (tmp_path / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
