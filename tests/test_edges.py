"""jaxvs.edges: the edge model of a CAD part, and refining a pose on an image by its edges.

Images are MuJoCo renders of the servo scene (``keypoint_net.scene.ServoScene``, a normal
condition: plain table, two lights, sensor noise) at poses chosen here; the refinement programs
are compiled once per module (float32) and shared.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import trimesh

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is first imported: offscreen renders

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from helpers import look_at_part, render_servo_scene  # noqa: E402

from jaxvs import camera, edges, ekf, objects, se3, so3  # noqa: E402

W, H = camera.D435_SIZE


@pytest.fixture(scope="module")
def scene_k():
    from keypoint_net import render

    cfg = render.RenderConfig(height=H, width=W)
    return cfg, np.asarray(render.camera_matrix(cfg), np.float64)


_look = look_at_part
_render = render_servo_scene


def _kp_rms(T_a, T_b, X, K):
    def proj(T):
        p = X @ T[:3, :3].T + T[:3, 3]
        return np.stack([K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]], -1)  # fmt: skip

    return float(np.sqrt(np.mean(np.sum((proj(T_a) - proj(T_b)) ** 2, -1))))


def _perturbed(T, rot, trans):
    out = np.array(T, np.float64)
    out[:3, :3] = np.asarray(so3.exp(jnp.asarray(rot, jnp.float64))) @ out[:3, :3]
    out[:3, 3] += np.asarray(trans)
    return out


def _bracket():
    """A user's part, not a built-in one: an L-profile bracket from an STL (benchmarks.visp_mbt)."""
    from benchmarks.visp_mbt import l_bracket

    return l_bracket("bracket")


def _start(T, X, K, px):
    """A start pose ``px`` RMS keypoint pixels from ``T``: a fixed mix of a turn and a move,
    scaled by bisection (a filter's prior once it tracks)."""
    lo, hi = 0.0, 4.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        T0 = _perturbed(T, mid * np.array([0.03, -0.02, 0.02]), mid * np.array([2e-3, -2e-3, 4e-3]))
        lo, hi = (mid, hi) if _kp_rms(T0, T, X, K) < px else (lo, mid)
    return _perturbed(T, hi * np.array([0.03, -0.02, 0.02]), hi * np.array([2e-3, -2e-3, 4e-3]))


@pytest.fixture(scope="module")
def parts():
    return {"zigzag": objects.get("zigzag"), "gear": objects.get("gear"), "bracket": _bracket()}


@pytest.fixture(scope="module")
def cases(scene_k, parts):
    """(part, image, T_true): two built-in parts at two views each, and the user's bracket."""
    cfg, _ = scene_k
    views = [((0.03, -0.06, 0.17), 0.4), ((-0.05, 0.04, 0.2), -1.0)]  # the servo's range
    out = []
    for name in ("zigzag", "gear", "bracket"):
        for pos, roll in views[: 1 if name == "bracket" else 2]:
            T = _look(pos, roll=roll)
            out.append((name, _render(parts[name], T, cfg), T))
    return out


@pytest.fixture(scope="module")
def run():
    """The module's one jitted refinement: each configuration compiles once, whichever test
    uses it (every edge model has the same shapes)."""
    return jax.jit(edges.refine, static_argnames="cfg")


def _view(cases, i, K, start_px):
    """Case ``i``'s image, true pose, edge model, keypoints and a start ``start_px`` off."""
    name, img, T = cases[i]
    obj = objects.get(name)
    X = np.asarray(obj.keypoints, np.float64)
    return img, T, edges.model(obj), X, jnp.asarray(_start(T, X, K, start_px), jnp.float32)


@pytest.fixture(scope="module")
def refiners(scene_k, parts, run):
    """One jitted refinement per part."""
    _, K = scene_k
    return {
        name: (lambda img, T, em=edges.model(obj): run(img, T, em, K, cfg=edges.RefineConfig()))
        for name, obj in parts.items()
    }


# ---------------------------------------------------------------------------------------------
# The edge model


def _box(tmp_path, size=(0.04, 0.03, 0.02)):
    path = tmp_path / "box.stl"
    trimesh.creation.box(extents=size).export(path)
    return objects.load(path, "box", units="m")


def test_a_box_has_its_twelve_edges_and_nothing_else(tmp_path):
    obj = _box(tmp_path)
    em = edges.model(obj, max_points=600)
    v = np.asarray(em.valid)
    p = np.asarray(em.points)[v]
    assert 500 <= v.sum() <= 600
    assert np.all(np.asarray(em.crease)[v])  # every box edge is a 90 degree crease
    lo, hi = obj.mesh.bounds
    # Each point lies on an edge of the box: two of its coordinates on the bounds.
    on_bound = np.isclose(p, lo, atol=1e-9) | np.isclose(p, hi, atol=1e-9)
    assert np.all(on_bound.sum(1) == 2)
    # The tangent is along the free coordinate; the two normals are the faces' normals.
    tan = np.asarray(em.tangents)[v]
    np.testing.assert_allclose(np.abs(tan), (~on_bound).astype(float), atol=1e-9)
    nrm = np.asarray(em.normals)[v]
    for k in range(2):
        axis = np.argmax(np.abs(nrm[:, k]), 1)
        assert np.all(on_bound[np.arange(len(p)), axis])
        side = np.isclose(p[np.arange(len(p)), axis], hi[axis], atol=1e-9)
        np.testing.assert_array_equal(
            np.sign(nrm[np.arange(len(p)), k, axis]), np.where(side, 1, -1)
        )
    # No diagonal of a flat face is an edge: its points would have one coordinate on a bound.
    total = 4 * (0.04 + 0.03 + 0.02)
    gaps = total / v.sum()
    assert gaps < 0.04 / 10


def _segment_hits(origin, point, tri):
    """Exact segment-triangle test (NumPy), strictly before the point."""
    d = point - origin
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    pv = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, pv)
    ok = np.abs(det) > 1e-15
    inv = np.where(ok, 1 / np.where(ok, det, 1), 0)
    s = origin - tri[:, 0]
    u = np.einsum("ij,ij->i", s, pv) * inv
    q = np.cross(s, e1)
    w = (q @ d) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    return np.any(ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 1e-9) & (t < 1 - 5e-4))


def test_the_self_occlusion_table_agrees_with_an_exact_ray_test():
    obj = objects.get("connector")  # concave: cells and pins hide one another
    em = edges.model(obj)
    tri = np.asarray(obj.mesh.vertices)[np.asarray(obj.mesh.faces)]
    rng = np.random.default_rng(1)
    rows = rng.choice(em.view_dirs.shape[0], 6, replace=False)
    pts = np.flatnonzero(np.asarray(em.valid))
    pts = rng.choice(pts, 150, replace=False)
    P = np.asarray(em.points, np.float64)
    N = np.asarray(em.normals, np.float64)
    centre = np.asarray(em.centre, np.float64)
    agree, hidden = 0, 0
    for r in rows:
        origin = centre + 0.2 * np.asarray(em.view_dirs[r], np.float64)
        for i in pts:
            probe = P[i] + 2e-5 * N[i].sum(0)
            exact = not _segment_hits(origin, probe, tri)
            agree += exact == bool(em.unoccluded[r, i])
            hidden += not exact
    assert hidden > 50  # the test sees occlusion at all
    assert agree / (len(rows) * len(pts)) > 0.98


def test_model_refuses_bad_options(tmp_path):
    obj = _box(tmp_path)
    for kw, word in [
        (dict(crease_deg=0.0), "crease_deg"),
        (dict(crease_deg=200.0), "crease_deg"),
        (dict(smooth_deg=40.0, crease_deg=30.0), "smooth_deg"),
        (dict(max_points=0), "max_points"),
        (dict(n_views=0), "n_views"),
        (dict(ref_distance=-1.0), "ref_distance"),
    ]:
        with pytest.raises(ValueError, match=word):
            edges.model(obj, **kw)
    with pytest.raises(ValueError, match="obj"):
        edges.model("zigzag")


# ---------------------------------------------------------------------------------------------
# Refinement


@pytest.mark.slow
def test_refinement_converges_from_a_filter_like_prior(cases, refiners, scene_k, parts):
    _, K = scene_k
    for name, img, T in cases:
        X = np.asarray(parts[name].keypoints, np.float64)
        T0 = _start(T, X, K, 6.0)
        start = _kp_rms(T0, T, X, K)
        T_r, info = refiners[name](img, jnp.asarray(T0, jnp.float32))
        err = _kp_rms(np.asarray(T_r, np.float64), T, X, K)
        assert abs(start - 6.0) < 0.01
        assert bool(info.ok), (name, info)
        assert err < 0.6, (name, start, err)
        assert float(info.rms_px) < 1.0
        assert int(info.n_used) >= 50


def test_refinement_from_the_truth_stays_there(cases, refiners, scene_k, parts):
    _, K = scene_k
    for name, img, T in cases:
        X = np.asarray(parts[name].keypoints, np.float64)
        T_r, info = refiners[name](img, jnp.asarray(T, jnp.float32))
        assert bool(info.ok)
        assert _kp_rms(np.asarray(T_r, np.float64), T, X, K) < 0.4


@pytest.mark.slow
def test_the_covariance_is_symmetric_positive_definite_and_scales_with_cov_scale(
    cases, refiners, scene_k
):
    _, K = scene_k
    name, img, T = cases[0]
    T32 = jnp.asarray(T, jnp.float32)
    _, info = refiners[name](img, T32)
    cov = np.asarray(info.cov, np.float64)
    np.testing.assert_allclose(cov, cov.T, rtol=1e-5, atol=1e-14)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    em = edges.model(objects.get(name))
    scaled = edges.RefineConfig(cov_scale=3.0 * edges.RefineConfig().cov_scale)
    _, info3 = edges.refine(img, T32, em, K, scaled)
    np.testing.assert_allclose(
        np.asarray(info3.cov), 3.0 * cov, rtol=1e-3
    )  # float32, jitted against op by op


def test_an_image_without_the_part_or_a_pose_behind_the_camera_gives_the_pose_back(cases, refiners):
    name, img, T = cases[0]
    T32 = jnp.asarray(T, jnp.float32)
    for image, pose in [
        (np.zeros_like(img), T32),  # nothing to see
        (img, T32.at[2, 3].set(-0.2)),  # behind the camera
        (img, T32.at[0, 3].set(5.0)),  # far outside the image
    ]:
        T_r, info = refiners[name](image, pose)
        assert not bool(info.ok)
        np.testing.assert_array_equal(np.asarray(T_r), np.asarray(pose))
        assert not any(np.any(np.isnan(np.asarray(x))) for x in jax.tree.leaves(info))
        np.testing.assert_array_equal(np.asarray(info.cov), np.eye(6))


@pytest.mark.slow
def test_a_smooth_part_without_creases_is_not_trusted(tmp_path, scene_k):
    cfg, K = scene_k
    path = tmp_path / "ball.stl"
    trimesh.creation.icosphere(subdivisions=3, radius=0.02).export(path)
    ball = objects.load(path, "ball", units="m")
    em = edges.model(ball)
    assert not np.any(np.asarray(em.crease) & np.asarray(em.valid))
    T = _look((0.03, -0.05, 0.2), target=(0.0, 0.0, 0.02))
    img = _render(ball, T, cfg)
    # A sphere's outline does not fix its rotation: not trusted, however well it fits.
    T_r, info = edges.refine(img, T, em, K)
    assert not bool(info.ok)
    np.testing.assert_array_equal(np.asarray(T_r), T)


@pytest.mark.slow
def test_several_starts_keep_the_best(cases, refiners, scene_k):
    _, K = scene_k
    name, img, T = cases[1]
    em = edges.model(objects.get(name))
    X = np.asarray(objects.get(name).keypoints, np.float64)
    far = _perturbed(T, [0.0, 0.0, 0.9], [0.03, 0.0, 0.0])  # hopeless on its own
    near = _perturbed(T, [0.02, 0.01, 0.0], [0.0, 0.002, 0.0])
    T_r, info = edges.refine(img, far, em, K, starts=jnp.asarray(near[None]))
    assert int(info.start) == 1
    assert bool(info.ok)
    assert _kp_rms(np.asarray(T_r, np.float64), T, X, K) < 0.6


@pytest.mark.slow
def test_the_default_keeps_the_best_of_its_three_paths(cases, scene_k, run):
    """Each start is refined on the contour, on every edge and at the finest level alone: the
    default's final score is the lowest of the three single-path refinements' (it runs the same
    paths and keeps the lowest)."""
    _, K = scene_k
    img, T, em, X, start = _view(cases, 1, K, 6.0)
    single = [
        edges.RefineConfig(coarse="contour", fine_path=False),
        edges.RefineConfig(coarse="all", fine_path=False),
        edges.RefineConfig(levels=1, iterations=8),
    ]
    scores = [float(run(img, start, em, K, cfg=cfg)[1].score) for cfg in single]
    _, info = run(img, start, em, K, cfg=edges.RefineConfig())
    assert float(info.score) <= min(scores) + 1e-5
    assert float(info.score) >= min(scores) - 1e-3  # one of the three, not a better fourth


@pytest.mark.slow
def test_a_start_at_the_finest_levels_minimum_skips_the_coarse_paths(cases, scene_k, run):
    """The finest level alone runs first: where it ends trusted having hardly moved its start,
    that is the answer, even where a coarse path would have scored lower (this gear view: the
    full refinement ends elsewhere); from a start it has to move, the three paths decide as
    without the early acceptance."""
    _, K = scene_k
    img, T, em, X, start = _view(cases, 3, K, 6.0)
    fine = edges.RefineConfig(levels=1, iterations=8)
    full = edges.RefineConfig(early_accept_px=0.0)
    T_fix, _ = run(img, run(img, jnp.asarray(T, jnp.float32), em, K, cfg=fine)[0], em, K, cfg=fine)
    T_a, info_a = run(img, T_fix, em, K, cfg=edges.RefineConfig())
    T_f, info_f = run(img, T_fix, em, K, cfg=fine)
    assert bool(info_a.ok)
    np.testing.assert_allclose(np.asarray(T_a), np.asarray(T_f), atol=1e-6)
    assert float(info_a.score) == pytest.approx(float(info_f.score), abs=1e-6)
    T_full, info_full = run(img, T_fix, em, K, cfg=full)
    assert np.max(np.abs(np.asarray(T_full) - np.asarray(T_f))) > 1e-5  # a coarse path won there
    assert float(info_full.score) < float(info_f.score)
    T_b, info_b = run(img, start, em, K, cfg=edges.RefineConfig())
    T_c, info_c = run(img, start, em, K, cfg=full)
    np.testing.assert_allclose(np.asarray(T_b), np.asarray(T_c), atol=1e-6)
    assert float(info_b.score) == pytest.approx(float(info_c.score), abs=1e-6)


@pytest.mark.slow
def test_the_tracking_settings_take_the_finest_level_from_a_tracking_prior(cases, scene_k, run):
    """``TRACKING`` accepts the finest level alone where it ends trusted within a few pixels of
    its start: from a prior 2 px off (a tracking filter's) its answer is the finest-level
    refinement's, and within 1 px of the truth."""
    _, K = scene_k
    img, T, em, X, start = _view(cases, 1, K, 2.0)
    T_t, info_t = run(img, start, em, K, cfg=edges.TRACKING)
    T_f, info_f = run(img, start, em, K, cfg=edges.RefineConfig(levels=1, iterations=8))
    assert bool(info_t.ok)
    np.testing.assert_allclose(np.asarray(T_t), np.asarray(T_f), atol=1e-6)
    assert _kp_rms(np.asarray(T_t, np.float64), T, X, K) < 1.0


@pytest.mark.slow
def test_the_wide_settings_reach_farther_than_the_defaults(cases, scene_k, run):
    """``WIDE``'s fourth path, coarse to fine on the contour from a fourth, coarser level,
    reaches a start 18 px off (PnP on a network's keypoints) that the defaults' three levels
    leave, on this gear view."""
    _, K = scene_k
    img, T, em, X, start = _view(cases, 3, K, 18.0)
    T_w, info_w = run(img, start, em, K, cfg=edges.WIDE)
    T_d, info_d = run(img, start, em, K, cfg=edges.RefineConfig())
    assert bool(info_w.ok) and _kp_rms(np.asarray(T_w, np.float64), T, X, K) < 1.0
    assert _kp_rms(np.asarray(T_d, np.float64), T, X, K) > 10.0


@pytest.mark.slow
def test_refine_is_vmappable(cases, scene_k):
    _, K = scene_k
    em = edges.model(objects.get("zigzag"))
    imgs = np.stack([cases[0][1], cases[1][1]])
    Ts = jnp.asarray(np.stack([cases[0][2], cases[1][2]]), jnp.float32)
    cfg = edges.RefineConfig(levels=1, iterations=2)
    T_b, info_b = jax.vmap(lambda i, T: edges.refine(i, T, em, K, cfg))(imgs, Ts)
    for k in range(2):
        T_1, info_1 = edges.refine(imgs[k], Ts[k], em, K, cfg)
        np.testing.assert_allclose(np.asarray(T_b[k]), np.asarray(T_1), atol=2e-5)
        assert bool(info_b.ok[k]) == bool(info_1.ok)


@pytest.mark.parametrize(
    "image, word",
    [
        (np.zeros((H, W), np.float32), "uint8"),
        (np.zeros((H, W, 4), np.uint8), r"\(H, W, 3\)"),
        (np.zeros((H, W, 3, 1), np.uint8), r"\(H, W\)"),
        (np.zeros((240, 320, 3), np.uint8), "principal point"),
    ],
)
def test_bad_images_are_refused(image, word, scene_k):
    _, K = scene_k
    em = edges.model(objects.get("zigzag"))
    with pytest.raises(ValueError, match=word):
        edges.refine(image, np.eye(4), em, K)


def test_bad_poses_and_configurations_are_refused(scene_k):
    _, K = scene_k
    em = edges.model(objects.get("zigzag"))
    img = np.zeros((H, W, 3), np.uint8)
    with pytest.raises(ValueError, match="T_co"):
        edges.refine(img, np.eye(3), em, K)
    with pytest.raises(ValueError, match="starts"):
        edges.refine(img, np.eye(4), em, K, starts=np.eye(4))
    with pytest.raises(ValueError, match="cfg"):
        edges.refine(img, np.eye(4), em, K, cfg={"levels": 2})
    for kw, word in [
        (dict(levels=0), "levels"),
        (dict(iterations=(1, 2)), "iterations"),
        (dict(kernel="huber"), "kernel"),
        (dict(select="best"), "select"),
        (dict(coarse="none"), "coarse"),
        (dict(blur=-1.0), "blur"),
        (dict(cov_scale=0.0), "cov_scale"),
        (dict(jitter=13), "jitter"),
        (dict(min_points=3), "min_points"),
        (dict(colour="yes"), "colour"),
        (dict(fine_path=1), "fine_path"),
        (dict(wide_path="no"), "wide_path"),
        (dict(early_accept_px=-1.0), "early_accept_px"),
        (dict(early_accept_px=float("nan")), "early_accept_px"),
        (dict(max_rms_px=0.0), "max_rms_px"),
    ]:
        with pytest.raises(ValueError, match=word):
            edges.RefineConfig(**kw)


# ---------------------------------------------------------------------------------------------
# Keypoints for the filter


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_keypoint_covariances_are_the_pose_covariance_pushed_through_the_projection(dtype):
    X = jnp.asarray(objects.get("cat").keypoints, dtype)
    K = jnp.asarray(camera.D435_K, dtype)
    T = jnp.asarray(_perturbed(np.eye(4), [0.3, -0.2, 0.1], [0.01, -0.02, 0.2]), dtype)
    A = jax.random.normal(jax.random.PRNGKey(0), (6, 6), dtype)
    cov = 1e-6 * (A @ A.T + 0.1 * jnp.eye(6, dtype=dtype))
    z, Q = edges.keypoints(T, cov, X, K, inflate=2.0, floor_px=0.1)
    C, t = se3.to_rt(T)

    def pixels(dx):
        t2, C2 = ekf.retract(t, C, dx)
        return camera.project(K, X @ C2.T + t2)

    J = jax.jacfwd(pixels)(jnp.zeros(6, dtype))  # (N, 2, 6)
    want = 2.0 * jnp.einsum("nij,jk,nlk->nil", J, cov, J) + 0.01 * jnp.eye(2, dtype=dtype)
    rtol = 1e-4 if dtype == jnp.float32 else 1e-9
    np.testing.assert_allclose(np.asarray(z), np.asarray(pixels(jnp.zeros(6, dtype))), rtol=rtol)
    np.testing.assert_allclose(np.asarray(Q), np.asarray(want), rtol=rtol, atol=1e-9)
    # The default inflation is N / 3.
    _, Q3 = edges.keypoints(T, cov, X, K, floor_px=0.1)
    n = X.shape[0]
    np.testing.assert_allclose(
        np.asarray(Q3 - 0.01 * jnp.eye(2, dtype=dtype)),
        np.asarray((n / 3.0) / 2.0 * (Q - 0.01 * jnp.eye(2, dtype=dtype))),
        rtol=rtol, atol=1e-9,
    )  # fmt: skip


@pytest.mark.slow
def test_refinement_in_float64_agrees_with_float32(cases, refiners, scene_k):
    _, K = scene_k
    name, img, T = cases[0]
    em = edges.model(objects.get(name), dtype=jnp.float64)
    T0 = _start(T, np.asarray(objects.get(name).keypoints, np.float64), K, 6.0)
    T64, info64 = jax.jit(edges.refine)(img, jnp.asarray(T0, jnp.float64), em, jnp.asarray(K))
    T32, info32 = refiners[name](img, jnp.asarray(T0, jnp.float32))
    assert T64.dtype == jnp.float64 and info64.cov.dtype == jnp.float64
    assert bool(info64.ok) and bool(info32.ok)
    X = np.asarray(objects.get(name).keypoints, np.float64)
    assert _kp_rms(np.asarray(T64), np.asarray(T32, np.float64), X, K) < 0.05
