"""Specification of the rendered closed loop (keypoint_net.scene, keypoint_net.closed_loop) and
``jaxvs evaluate --detector network``."""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from jaxvs import cli, detector, edges, evaluation, objects, scenarios, servo  # noqa: E402
from keypoint_net import closed_loop, render, scene, weights  # noqa: E402

pytestmark = pytest.mark.slow

CFG = render.RenderConfig(height=64, width=80)


def _scenario(adverse: bool, seed: int = 3):
    obj = objects.get("gear")
    X = jnp.asarray(obj.keypoints, jnp.float32)
    K = jnp.asarray(closed_loop.controller_K(render.camera_matrix(render.DEFAULT)), jnp.float32)
    return scenarios.sample(jax.random.PRNGKey(seed), X, K, adverse)


def _params(sc, seed=7) -> scene.SceneParams:
    o = sc.occluders
    return scene.SceneParams(
        np.asarray(o.centre), np.asarray(o.half), np.asarray(o.C), np.asarray(o.valid),
        np.asarray(sc.distractor), bool(sc.adverse), seed,
    )  # fmt: skip


@pytest.fixture(scope="module")
def servo_scene():
    s = scene.ServoScene("gear", CFG)
    yield s
    s.close()


def test_scene_render_is_deterministic_in_pose_frame_and_seed(servo_scene):
    sc = _scenario(True)
    p = _params(sc)
    a = servo_scene.render(np.asarray(sc.T_co), 5, p)
    b = servo_scene.render(np.asarray(sc.T_co), 5, p)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (64, 80, 3) and a.dtype == np.uint8
    c = servo_scene.render(np.asarray(sc.T_co), 5, _params(sc, seed=8))
    assert not np.array_equal(a, c)


def test_part_is_seen_where_the_camera_model_projects_it(servo_scene):
    sc = _scenario(False)
    T = np.asarray(sc.T_cdo, np.float64)
    mask = servo_scene.visible_mask(T, 0, _params(sc))
    assert mask.sum() > 20
    K = render.camera_matrix(CFG)
    X = np.asarray(objects.get("gear").mesh.vertices)
    p = X @ T[:3, :3].T + T[:3, 3]
    uv = (p[:, :2] / p[:, 2:]) * np.diag(K)[:2] + K[:2, 2]
    ys, xs = np.nonzero(mask)
    # the silhouette's bounding box is the projected mesh's, to a pixel
    assert abs(xs.min() - uv[:, 0].min()) <= 1.5 and abs(xs.max() - uv[:, 0].max()) <= 1.5
    assert abs(ys.min() - uv[:, 1].min()) <= 1.5 and abs(ys.max() - uv[:, 1].max()) <= 1.5


def test_normal_scenes_have_no_occluders_and_static_lighting(servo_scene):
    sc = _scenario(False)
    p = _params(sc)
    T = np.asarray(sc.T_cdo)
    full = servo_scene.visible_mask(T, 0, p)
    late = servo_scene.visible_mask(T, 299, p)
    np.testing.assert_array_equal(full, late)
    a = servo_scene.render(T, 0, p).astype(float)
    b = servo_scene.render(T, 299, p).astype(float)
    assert np.abs(a - b).mean() < 3.0  # sensor noise only


def test_adverse_hand_slides_into_its_scenario_place(servo_scene):
    sc = _scenario(True)
    p = _params(sc)
    ev = servo_scene._events(p.seed)
    start = ev["hand_start"]
    servo_scene.visible_mask(np.asarray(sc.T_co), start, p)
    before = servo_scene.d.mocap_pos[servo_scene.box_mocap[1]].copy()
    servo_scene.visible_mask(np.asarray(sc.T_co), start + scene.HAND_SLIDE_FRAMES, p)
    after = servo_scene.d.mocap_pos[servo_scene.box_mocap[1]].copy()
    np.testing.assert_allclose(after, np.asarray(sc.occluders.centre[1]), atol=1e-6)
    assert np.linalg.norm(before - after) == pytest.approx(0.25, abs=1e-6)


def test_adverse_lighting_jumps_change_the_image():
    s = scene.ServoScene("gear", CFG)
    try:
        sc = _scenario(True)
        for seed in range(40):  # a seed with a jump after frame 0
            p = _params(sc, seed)
            jumps = [t for t, _, _ in s._events(seed)["jumps"] if t > 0]
            if jumps:
                break
        T = np.asarray(sc.T_co)
        a = s.render(T, jumps[0] - 1, p).astype(float)
        b = s.render(T, jumps[0], p).astype(float)
        assert np.abs(a - b).mean() > 3.0
    finally:
        s.close()


def test_controller_K_maps_render_pixels_to_full_image_pixels():
    K_r = render.camera_matrix(render.DEFAULT)
    K = closed_loop.controller_K(K_r)
    rng = np.random.default_rng(0)
    p = rng.uniform([-0.05, -0.05, 0.2], [0.05, 0.05, 0.4], (20, 3))
    uv_r = p[:, :2] / p[:, 2:] * np.diag(K_r)[:2] + K_r[:2, 2]
    uv = p[:, :2] / p[:, 2:] * np.diag(K)[:2] + K[:2, 2]
    np.testing.assert_allclose(uv, 2 * uv_r + 0.5, atol=1e-9)


@pytest.fixture(scope="module")
def gear_detector():
    dets, K = closed_loop.detectors(["gear"])
    yield dets["gear"], K
    closed_loop.close_pools()


def test_network_detector_under_jit_and_vmap_gives_measurements(gear_detector):
    (factory, args), K = gear_detector
    sc = jax.tree.map(lambda a, b: jnp.stack([a, b]), _scenario(False), _scenario(True, 4))
    det = factory(None, jnp.asarray(K, jnp.float32), args)

    @jax.jit
    def two_frames(keys, sc):
        def one(k, s):
            st = det.init(k, s)
            st, m0 = det.measure(st, k, s.T_cdo)
            st, m1 = det.measure(st, jax.random.fold_in(k, 1), s.T_cdo)
            return st.frame, m0, m1

        return jax.vmap(one)(keys, sc)

    frame, m0, m1 = two_frames(jax.random.split(jax.random.PRNGKey(0), 2), sc)
    assert np.asarray(frame).tolist() == [2, 2]
    for m in (m0, m1):
        assert isinstance(m, detector.Measurement)
        assert m.z.shape == (2, 9, 2) and m.Q.shape == (2, 9, 2, 2) and m.mask.dtype == bool
        z, mask = np.asarray(m.z), np.asarray(m.mask)
        assert np.all(np.isfinite(z)) and np.all(np.isfinite(np.asarray(m.Q)))
        assert np.all((z[mask] >= 0) & (z[mask] <= [640, 480]))
        np.testing.assert_array_equal(np.asarray(m.frame_ok), mask.any(-1))


def test_rendered_episode_runs_in_the_unchanged_engine(gear_detector):
    (factory, args), K = gear_detector
    K = jnp.asarray(K, jnp.float32)
    sc = _scenario(False)
    X = jnp.asarray(objects.get("gear").keypoints, jnp.float32)
    ctrl = servo.make_controller("ekf", X, K, 1 / 30)
    cfg = servo.EpisodeConfig(steps=4)
    det = factory(None, K, args)
    ep = jax.jit(lambda k: servo.episode(k, sc, evaluation.make_world("free", cfg.dt), det, ctrl,
                                         cfg))(jax.random.PRNGKey(1))  # fmt: skip
    assert ep.v.shape == (4, 6) and np.all(np.isfinite(np.asarray(ep.v)))
    # the camera moved, so later frames were rendered at other poses
    assert not np.allclose(np.asarray(ep.T_co[0]), np.asarray(ep.T_co[-1]))


def test_detectors_refuse_weights_with_different_cameras(tmp_path):
    w = weights.load("gear")
    other = tmp_path / "other.npz"
    weights.save(other, w.params, w.model_cfg, w.vote_cfg, w.cov_scale, np.asarray(w.K) * 1.1,
                 w.image_size, w.info)  # fmt: skip
    with pytest.raises(ValueError, match="camera"):
        closed_loop.detectors(["gear", "pipe"], weights={"pipe": str(other)})


def test_evaluate_needs_a_detector_for_every_object():
    with pytest.raises(ValueError, match="pipe"):
        evaluation.evaluate(
            jax.random.PRNGKey(0), ["gear", "pipe"], ["ekf"], ["normal"], 1,
            detectors={"gear": (evaluation.scene_detector, None)},
        )  # fmt: skip


def test_cli_evaluate_with_the_network_detector(tmp_path):
    out = tmp_path / "net"
    rc = cli.main(["evaluate", "--detector", "network", "--refine", "none", "--objects", "gear",
                   "--trials", "1", "--steps", "6", "--methods", "ekf", "--conditions", "adverse",
                   "--quiet",
                   "--no-plots", "--out", str(out)])  # fmt: skip
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["detector"] == "network"
    assert set(summary["results"]["adverse"]) == {"ekf"}


def test_a_process_pool_renders_the_same_images_as_this_process():
    sc = [_scenario(False), _scenario(True, 4)]
    params = [_params(s, seed=i) for i, s in enumerate(sc)]
    T = np.stack([np.asarray(s.T_co, np.float64) for s in sc])
    frames = np.array([0, 7])
    try:
        here = closed_loop.render_batch("gear", CFG, T, frames, params, workers=1)
        pool = closed_loop.render_batch("gear", CFG, T, frames, params, workers=2)
    finally:
        closed_loop.close_pools()
    assert here.shape == (2, 64, 80, 3)
    np.testing.assert_array_equal(here, pool)


def test_stopped_trials_are_not_rendered():
    """The detector's host render leaves the images of inactive trials (stopped episodes, whose
    measurement the engine discards) black and renders the others as render_batch does."""
    sc = [_scenario(False), _scenario(True, 4), _scenario(False, 5)]
    T = np.stack([np.asarray(s.T_co, np.float64) for s in sc])
    frames, seeds = np.array([0, 7, 3]), np.array([0, 1, 2])
    o = [s.occluders for s in sc]
    stack = lambda f: np.stack([np.asarray(f(i)) for i in range(3)])  # noqa: E731
    args = (T, frames, seeds, stack(lambda i: o[i].centre), stack(lambda i: o[i].half),
            stack(lambda i: o[i].C), stack(lambda i: o[i].valid),
            stack(lambda i: sc[i].distractor), np.array([s.adverse for s in sc]))  # fmt: skip
    try:
        img = closed_loop.pools.host_render("gear", CFG, 1, *args, np.array([True, False, True]))
        want = closed_loop.render_batch(
            "gear", CFG, T[[0, 2]], frames[[0, 2]],
            [_params(sc[i], seed=int(seeds[i])) for i in (0, 2)],
        )  # fmt: skip
    finally:
        closed_loop.close_pools()
    assert img.shape == (3, 64, 80, 3)
    np.testing.assert_array_equal(img[1], 0)
    np.testing.assert_array_equal(img[[0, 2]], want)


def test_network_detector_refuses_a_camera_its_keypoints_are_not_in(gear_detector):
    (factory, args), K = gear_detector
    with pytest.raises(ValueError, match="K must be the controller camera"):
        factory(None, jnp.asarray(evaluation.D435_K, jnp.float32) * 1.1, args)


def test_isotropic_network_detector_reports_the_same_keypoints_with_one_covariance(gear_detector):
    (factory, args), K = gear_detector
    K = jnp.asarray(K, jnp.float32)
    sc = _scenario(False)
    iso = dataclasses.replace(factory, covariance="isotropic")(None, K, args)
    det = factory(None, K, args)
    key = jax.random.PRNGKey(2)
    _, m = jax.jit(lambda k: det.measure(det.init(k, sc), k, sc.T_cdo))(key)
    _, mi = jax.jit(lambda k: iso.measure(iso.init(k, sc), k, sc.T_cdo))(key)
    np.testing.assert_array_equal(np.asarray(mi.z), np.asarray(m.z))
    np.testing.assert_array_equal(np.asarray(mi.mask), np.asarray(m.mask))
    np.testing.assert_allclose(np.asarray(mi.Q), np.asarray(detector.isotropic(m).Q), rtol=1e-6)
    assert iso.measure_active is not None


def test_an_unknown_covariance_is_refused_naming_it():
    with pytest.raises(ValueError, match="covariance must be one of"):
        closed_loop.detectors(["gear"], covariance="diagonal")


def test_detectors_pass_the_refinement_settings_to_every_part_and_refuse_others():
    dets, _ = closed_loop.detectors(["gear", "pipe"], refine="edges", refine_cfg=edges.WIDE)
    assert all(factory.refine_cfg == edges.WIDE for factory, _ in dets.values())
    default, _ = closed_loop.detectors(["gear"], refine="edges")
    assert default["gear"][0].refine_cfg == closed_loop.REFINE_CFG
    with pytest.raises(ValueError, match="refine_cfg must be a jaxvs.edges.RefineConfig"):
        closed_loop.detectors(["gear"], refine="edges", refine_cfg={"wide_path": True})


# --------------------------------------------------------------------------------------------
# Controller-size renders, edge refinement and the model-based tracker


def test_renders_at_the_controller_size_have_the_controller_camera():
    cfg = closed_loop.image_config(render.DEFAULT, 640, 480)
    assert (cfg.width, cfg.height, cfg.fovy) == (640, 480, render.DEFAULT.fovy)
    want = closed_loop.controller_K(render.camera_matrix(render.DEFAULT))
    np.testing.assert_allclose(render.camera_matrix(cfg), want, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="integer multiple"):
        closed_loop.image_config(render.DEFAULT, 480, 360)


def test_the_network_sees_the_box_average_of_the_controller_size_render():
    sc = _scenario(False)
    cfg = closed_loop.image_config(render.DEFAULT, 640, 480)
    T = np.asarray(sc.T_cdo, np.float64)[None]
    try:
        img = closed_loop.render_batch("gear", cfg, T, np.array([0]), [_params(sc)])[0]
    finally:
        closed_loop.close_pools()
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    view = np.asarray(closed_loop.network_view(img, 2))
    want = img.astype(np.float64).reshape(240, 2, 320, 2, 3).mean((1, 3)) / 255.0
    assert view.shape == (240, 320, 3)
    np.testing.assert_allclose(view, want, atol=1e-6)


@pytest.fixture(scope="module")
def gear_edges():
    dets, K = closed_loop.detectors(["gear"], refine="edges")
    yield dets["gear"], jnp.asarray(K, jnp.float32)
    closed_loop.close_pools()


def test_refined_measurement_is_the_refined_pose_and_falls_back_to_the_network(gear_edges):
    """A perfect prior on a normal (clean) render: the keypoints are the refined pose's, within
    a pixel (RMS) of the truth. A refinement that is never trusted (an impossible residual
    bound), or one on a black frame (a stopped trial's), reports the network's keypoints."""
    (factory, args), K = gear_edges
    sc = _scenario(False)
    X = jnp.asarray(objects.get("gear").keypoints, jnp.float32)
    edge = factory(None, K, args)
    never = dataclasses.replace(
        factory, refine_cfg=dataclasses.replace(factory.refine_cfg, max_rms_px=1e-9)
    )(None, K, args)
    plain = dataclasses.replace(factory, refine="none")(None, K, args)
    prior = detector.Prior(T_co=sc.T_co, P=1e-6 * jnp.eye(6), ok=jnp.array(True))

    @jax.jit
    def frames(k):
        st = edge.init(k, sc)
        st_e, m_e = edge.measure_guided(st, k, sc.T_co, prior, True)
        st_b, m_black = edge.measure_guided(st, k, sc.T_co, prior, False)
        st_n, m_never = never.measure_guided(st, k, sc.T_co, prior, True)
        _, m_net = plain.measure_active(plain.init(k, sc), k, sc.T_co, True)
        _, m_net_black = plain.measure_active(plain.init(k, sc), k, sc.T_co, False)
        return st_e, m_e, st_b, m_black, st_n, m_never, m_net, m_net_black

    st_e, m_e, st_b, m_black, st_n, m_never, m_net, m_net_black = frames(jax.random.PRNGKey(0))
    assert bool(st_e.refine_ok) and float(st_e.refine_rms) < 2.0 and bool(st_e.tracking)
    uv, _ = detector.project_model(sc.T_co, X, K)
    mine, _ = detector.project_model(st_e.T_track, X, K)
    assert np.asarray(m_e.mask).all() and bool(m_e.frame_ok)
    np.testing.assert_allclose(np.asarray(m_e.z), np.asarray(mine), atol=1e-3)
    err = np.linalg.norm(np.asarray(m_e.z) - np.asarray(uv), axis=-1)
    assert np.sqrt(np.mean(err**2)) < 1.0, err
    assert np.all(np.linalg.eigvalsh(np.asarray(m_e.Q)) > 0)
    # never trusted: the network's own keypoints (the network runs twice in this program, and
    # XLA may fuse the two differently: float32 rounding apart, which the voting's covariance
    # refit amplifies, so to 1e-4 of each array's scale)
    assert not bool(st_n.refine_ok) and np.asarray(m_net.mask).sum() >= 4
    for a, b in zip(jax.tree.leaves(m_never), jax.tree.leaves(m_net), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4 * max(1.0, float(np.abs(b).max())))
    # a black image (a stopped trial's frame): no edges, so whatever the network makes of it
    assert not bool(st_b.refine_ok) and not np.isfinite(float(st_b.refine_rms))
    for a, b in zip(jax.tree.leaves(m_black), jax.tree.leaves(m_net_black), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.all(np.isfinite(np.asarray(m_black.z))) and np.all(np.isfinite(np.asarray(m_black.Q)))


def test_the_tracker_starts_from_the_network_and_then_tracks_without_it(gear_edges):
    """``mbt``: the first frame's pose comes from the network (PnP, then the edges); later
    frames refine from the tracked pose alone, so a tracker that never started finds nothing
    where the network would."""
    (factory, args), K = gear_edges
    sc = _scenario(False)
    X = jnp.asarray(objects.get("gear").keypoints, jnp.float32)
    mbt = factory.with_mode("mbt")(None, K, args)
    assert mbt.measure_guided is None and mbt.measure_active is not None

    @jax.jit
    def frames(k):
        st0 = mbt.init(k, sc)
        st1, m1 = mbt.measure(st0, k, sc.T_co)
        st2, m2 = mbt.measure_active(st1, k, sc.T_co, True)
        st_lost, m_lost = mbt.measure_active(st0, k, sc.T_co, True)
        return st1, m1, st2, m2, st_lost, m_lost

    st1, m1, st2, m2, st_lost, m_lost = frames(jax.random.PRNGKey(0))
    uv, _ = detector.project_model(sc.T_co, X, K)
    for st, m in ((st1, m1), (st2, m2)):
        assert bool(st.refine_ok) and bool(st.tracking) and bool(m.frame_ok)
        err = np.linalg.norm(np.asarray(m.z) - np.asarray(uv), axis=-1)[np.asarray(m.mask)]
        assert np.sqrt(np.mean(err**2)) < 3.0, err
    assert not bool(st_lost.tracking) and not bool(m_lost.frame_ok)
    assert not np.asarray(m_lost.mask).any()
    assert int(st2.frame) == 2


def test_cli_evaluate_refines_and_runs_the_tracker(tmp_path):
    out = tmp_path / "edges"
    rc = cli.main(["evaluate", "--detector", "network", "--refine", "edges", "--objects", "gear",
                   "--trials", "1", "--steps", "3", "--methods", "ekf,mbt", "--conditions",
                   "normal", "--quiet", "--no-plots", "--out", str(out)])  # fmt: skip
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["refine"] == "edges" and summary["detector"] == "network"
    res = summary["results"]["normal"]
    assert set(res) == {"ekf", "mbt"}
    for entry in res.values():
        assert entry["converged"] is not None and 0.0 <= entry["converged"] <= 1.0
        assert entry["pearson_unc_mean"] is None or np.isfinite(entry["pearson_unc_mean"])


def test_cli_refuses_the_tracker_without_the_network_and_an_unknown_refinement(tmp_path, capsys):
    base = ["evaluate", "--objects", "gear", "--trials", "1", "--steps", "2", "--quiet",
            "--no-plots", "--out", str(tmp_path)]  # fmt: skip
    assert cli.main(base + ["--methods", "mbt"]) == 2
    assert "error: --methods mbt needs --detector network" in capsys.readouterr().err
    assert cli.main(base + ["--refine", "edges"]) == 2
    assert "error: --refine applies to --detector network only" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(base + ["--detector", "network", "--refine", "lines"])
    assert "invalid choice: 'lines'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="'mbt' needs a detector with a 'mbt' mode"):
        evaluation.evaluate(jax.random.PRNGKey(0), ["gear"], ["mbt"], ["normal"], 1)
    with pytest.raises(ValueError, match="refine must be one of"):
        closed_loop.detectors(["gear"], refine="lines")
