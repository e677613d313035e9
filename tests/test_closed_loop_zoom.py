"""Specification of the second stage in the rendered loop (closed_loop.detectors(zoom=True)):
the crop follows the filter's prediction where it has one, the first stage's detection
elsewhere, and a second stage for another camera, or a full-frame file, is refused."""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from jaxvs import detector, edges, objects, scenarios, se3  # noqa: E402
from keypoint_net import closed_loop, crop, model, render, voting, weights  # noqa: E402

pytestmark = pytest.mark.slow

TINY = model.ModelConfig(widths=(8, 8, 16, 16, 16), context=(2,))
CROP = crop.CropConfig(size=32)


def _camera():
    cam = closed_loop.image_config(render.DEFAULT, 640, 480)
    return render.camera_matrix(cam), (480, 640)


def _zoom_file(path, K, size, zoom=True):
    params = model.init(jax.random.PRNGKey(1), TINY, (32, 32))
    info = {"zoom": {"crop": dataclasses.asdict(CROP)}} if zoom else {}
    return weights.save(path, params, TINY, voting.DEFAULT, 1.0, K, size, info)


@pytest.fixture(scope="module")
def gear_zoom(tmp_path_factory):
    K, size = _camera()
    path = _zoom_file(tmp_path_factory.mktemp("z") / "gear_zoom.npz", K, size)
    dets, Kc = closed_loop.detectors(["gear"], refine="edges", zoom=True,
                                     zoom_weights={"gear": path})  # fmt: skip
    yield dets["gear"], jnp.asarray(Kc, jnp.float32)
    closed_loop.close_pools()


def test_the_crop_follows_the_prior_and_else_the_first_stage(gear_zoom):
    (factory, args), K = gear_zoom
    assert factory.stage2 is not None and factory.stage2.crop_cfg == CROP
    # the refinement never trusted (and cheap to compile: one level, one iteration): the
    # measurement is the second stage's own keypoints
    cheap = edges.RefineConfig(levels=1, iterations=1, n_active=64, max_rms_px=1e-9)
    never = dataclasses.replace(factory, refine_cfg=cheap)(None, K, args)
    X = jnp.asarray(objects.get("gear").keypoints, jnp.float32)
    Kc = jnp.asarray(closed_loop.controller_K(render.camera_matrix(render.DEFAULT)), jnp.float32)
    sc = scenarios.sample(jax.random.PRNGKey(3), X, Kc, False)
    none = detector.Prior.none(jnp.float32)
    truth = detector.Prior(T_co=sc.T_co, P=jnp.eye(6), ok=jnp.array(True))
    away = detector.Prior(T_co=sc.T_co @ se3.exp(jnp.array([0.04, 0.0, 0.0, 0.0, 0.0, 0.0])),
                          P=jnp.eye(6), ok=jnp.array(True))  # fmt: skip
    behind = detector.Prior(T_co=jnp.diag(jnp.array([1.0, 1.0, 1.0, 1.0])).at[2, 3].set(-1.0),
                            P=jnp.eye(6), ok=jnp.array(True))  # fmt: skip
    unusable = dataclasses.replace(truth, ok=jnp.array(False))

    @jax.jit
    def measure(prior, k):
        st = never.init(k, sc)
        return never.measure_guided(st, k, sc.T_co, prior, True)[1]

    k = jax.random.PRNGKey(0)
    m = {n: measure(p, k) for n, p in dict(none=none, truth=truth, away=away, behind=behind,
                                           unusable=unusable).items()}  # fmt: skip
    for meas in m.values():
        assert np.all(np.isfinite(np.asarray(meas.z))) and np.all(np.isfinite(np.asarray(meas.Q)))
    same = lambda a, b: all(  # noqa: E731
        np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )
    # a prior that is not ok, or whose part is behind the camera, leaves the first stage's window
    assert same(m["unusable"], m["none"]) and same(m["behind"], m["none"])
    # a usable prior places the window: another prior, another crop, other keypoints
    assert not same(m["truth"], m["away"])


def test_second_stage_weights_for_another_camera_or_a_full_frame_file_are_refused(tmp_path):
    K, size = _camera()
    other = _zoom_file(tmp_path / "other.npz", K * np.array([[2, 1, 2], [1, 2, 2], [1, 1, 1]]),
                       (960, 1280))  # fmt: skip
    with pytest.raises(ValueError, match="trained for the camera"):
        closed_loop.detectors(["gear"], zoom=True, zoom_weights={"gear": other})
    full = _zoom_file(tmp_path / "full.npz", K, size, zoom=False)
    with pytest.raises(ValueError, match="not a second stage"):
        closed_loop.detectors(["gear"], zoom=True, zoom_weights={"gear": full})
    with pytest.raises(weights.WeightsNotFoundError, match="train_zoom"):
        closed_loop.detectors(["gear"], zoom=True, zoom_weights={"gear": tmp_path / "no.npz"})


def test_a_stage2_factory_without_its_parameters_is_refused(gear_zoom):
    (factory, args), K = gear_zoom
    with pytest.raises(ValueError, match="second stage's parameters"):
        factory(None, K, args[:3])


def test_cli_refuses_zoom_without_the_network_or_without_a_second_stage(tmp_path, capsys,
                                                                        monkeypatch):  # fmt: skip
    from jaxvs import cli

    base = ["evaluate", "--objects", "gear", "--trials", "1", "--steps", "2", "--quiet",
            "--no-plots", "--out", str(tmp_path)]  # fmt: skip
    assert cli.main(base + ["--zoom"]) == 2
    assert "error: --zoom applies to --detector network only" in capsys.readouterr().err
    monkeypatch.setattr(closed_loop.parts, "ZOOM_DIR", tmp_path / "none")
    assert cli.main(base + ["--detector", "network", "--zoom"]) == 2
    err = capsys.readouterr().err
    assert "no second-stage weights for part 'gear'" in err and "train_zoom" in err
