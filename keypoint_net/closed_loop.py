"""The rendered closed loop: jaxvs episodes whose keypoints come from images and the network.

:func:`network_detector` is a :class:`jaxvs.detector.Detector`, so the unchanged episode engine
(:func:`jaxvs.servo.episode`, ``lax.scan`` over time, ``vmap`` over trials) runs on pixels. At
every frame of every trial it

1. renders the eye-in-hand image of the trial's scene at the true camera pose
   (:class:`keypoint_net.scene.ServoScene`, MuJoCo, on the host through ``jax.pure_callback``;
   with ``vmap`` the callback receives the whole batch and spreads it over a process pool;
   trials whose episode has stopped are not rendered, since the engine discards their
   measurement: :attr:`jaxvs.detector.Detector.measure_active`);
2. runs the network and RANSAC voting (:func:`keypoint_net.voting.detect`) on the accelerator,
   batched over trials;
3. maps the keypoints and covariances from the render's pixels to the controller's camera and
   hands them to the controller as a :class:`jaxvs.detector.Measurement`.

The EKF's motion prior stays the velocity actually commanded (the engine's coupling); the images
follow the motion the controller caused.

Cameras. The network works at its weights' image size (240 x 320, the D435 colour camera at half
resolution, ``K_r``). The controllers run in the full 480 x 640 image of :func:`controller_K`:
``u = s u_r + (s - 1) / 2`` with ``s = 2`` (pixel centres), covariances times ``s^2``.

Host resources. Render pools are kept per (part, image settings, workers) in a module-level
cache, like compiled programs; :func:`close_pools` frees them.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import multiprocessing
import os

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import camera, detector
from keypoint_net import render, scene, voting
from keypoint_net import weights as _weights

__all__ = [
    "NetworkDetector",
    "network_detector",
    "controller_K",
    "detectors",
    "render_batch",
    "close_pools",
    "SCALE",
]

SCALE = 2
"""Controller pixels per render pixel (640 x 480 controller image, 320 x 240 renders)."""


def controller_K(K_render, scale: int = SCALE) -> np.ndarray:
    """(3, 3) intrinsics of the ``scale`` x larger image with the same optics."""
    K = np.array(K_render, np.float64)
    out = K.copy()
    out[:2, :2] *= scale
    out[:2, 2] = scale * K[:2, 2] + (scale - 1) / 2
    return out


# --------------------------------------------------------------------------------------------
# Host side: render pools


_POOLS: dict = {}
_WORKER_SCENE: dict = {}


def _worker_scene(name: str, cfg_items: tuple) -> scene.ServoScene:
    key = (name, cfg_items)
    if key not in _WORKER_SCENE:
        for s in _WORKER_SCENE.values():  # one OpenGL context per process at a time
            s.close()
        _WORKER_SCENE.clear()
        cfg = dict(cfg_items)
        cfg["distance"] = tuple(cfg["distance"])
        _WORKER_SCENE[key] = scene.ServoScene(name, render.RenderConfig(**cfg))
    return _WORKER_SCENE[key]


def _render_chunk(name, cfg_items, T_co, frame, params):
    sc = _worker_scene(name, cfg_items)
    return np.stack([sc.render(T, f, p) for T, f, p in zip(T_co, frame, params, strict=True)])


def _pool(workers: int):
    """``workers`` render processes, or for 1 a single thread of this process: an OpenGL
    context is current on one thread, and JAX runs callbacks on threads of its own."""
    if workers not in _POOLS:
        os.environ.setdefault("MUJOCO_GL", "egl")
        if workers <= 1:
            _POOLS[workers] = concurrent.futures.ThreadPoolExecutor(1, "jaxvs-render")
        else:  # spawn: the callback runs on a JAX thread, where fork is unsafe
            ctx = multiprocessing.get_context("spawn")
            _POOLS[workers] = concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx)
    return _POOLS[workers]


def _close_scenes() -> None:
    for s in _WORKER_SCENE.values():
        s.close()
    _WORKER_SCENE.clear()


def close_pools() -> None:
    """Shut down the render processes and threads and free their render contexts."""
    thread = _POOLS.get(1)
    if thread is not None:
        thread.submit(_close_scenes).result()
    for p in _POOLS.values():
        p.shutdown(cancel_futures=True)
    _POOLS.clear()


def render_batch(name, cfg: render.RenderConfig, T_co, frame, params, workers: int = 1):
    """Images (B, H, W, 3) uint8 of ``B`` trials: poses ``T_co`` (B, 4, 4), ``frame`` (B,),
    ``params`` a list of :class:`keypoint_net.scene.SceneParams`; ``workers`` processes."""
    items = tuple(sorted({**dataclasses.asdict(cfg), "distance": tuple(cfg.distance)}.items()))
    B = len(T_co)
    if workers <= 1:
        return _pool(1).submit(_render_chunk, name, items, T_co, frame, params).result()
    n = min(workers, B)
    bounds = np.linspace(0, B, n + 1).astype(int)
    futs = [
        _pool(workers).submit(_render_chunk, name, items, T_co[a:b], frame[a:b], params[a:b])
        for a, b in zip(bounds[:-1], bounds[1:], strict=True)
    ]
    return np.concatenate([f.result() for f in futs])


def _host_render(
    name, cfg, workers, T_co, frame, seed, centre, half, C, valid, distractor, adv, active
):
    """Images of the ``active`` trials; the others (stopped episodes, whose measurement the
    engine discards) are left black and not rendered."""
    T_co = np.asarray(T_co, np.float64)
    single = T_co.ndim == 2
    arrs = [
        np.asarray(a) for a in (T_co, frame, seed, centre, half, C, valid, distractor, adv, active)
    ]
    if single:
        arrs = [a[None] for a in arrs]
    T_co, frame, seed, centre, half, C, valid, distractor, adv, active = arrs
    run = np.flatnonzero(np.broadcast_to(active, (len(T_co),)))
    img = np.zeros((len(T_co), cfg.height, cfg.width, 3), np.uint8)
    if len(run):
        params = [
            scene.SceneParams(
                centre[i], half[i], C[i], valid[i], distractor[i], bool(adv[i]), int(seed[i])
            )  # fmt: skip
            for i in run
        ]
        img[run] = render_batch(name, cfg, T_co[run], frame[run].astype(int), params, workers)
    return img[0] if single else img


# --------------------------------------------------------------------------------------------
# Device side: the detector


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NetworkDetectorState:
    frame: jax.Array
    seed: jax.Array
    occluders: object
    distractor: jax.Array
    adverse: jax.Array


@dataclasses.dataclass(frozen=True)
class NetworkDetector:
    """A hashable detector factory for :func:`jaxvs.evaluation.run_method`.

    ``factory(batch, K, (params, cov_scale)) -> jaxvs.detector.Detector``: the weights' arrays
    are runtime arguments (not constants baked into the program); everything here is static.

    Attributes:
      name: the part (its render scene).
      model_cfg, vote_cfg: the weights' configurations.
      render_cfg: the weights' :class:`keypoint_net.render.RenderConfig` (image size, fovy).
      workers: render processes (1: render in the calling process).
      width, height: the controller image, px.
      covariance: the keypoints' covariances: ``"reported"`` (the voting's, scaled; the
        paper's) or ``"isotropic"`` (:func:`jaxvs.detector.isotropic`: the frame's mean, no
        per-keypoint weights).
    """

    name: str
    model_cfg: object
    vote_cfg: object
    render_cfg: render.RenderConfig
    workers: int = 1
    width: int = 640
    height: int = 480
    covariance: str = "reported"

    def __post_init__(self):
        _check_covariance(self.covariance)

    def __call__(self, batch, K, args) -> detector.Detector:
        """Raises ``ValueError`` when a concrete ``K`` is not the controller camera the keypoints
        are reported in (:func:`controller_K` of the render's; a traced ``K`` is not checked)."""
        if not isinstance(K, jax.core.Tracer):
            want = controller_K(
                render.camera_matrix(self.render_cfg), self.width / self.render_cfg.width
            )
            if not np.allclose(np.asarray(K, np.float64), want, rtol=1e-5):
                raise ValueError(
                    f"K must be the controller camera the network's keypoints are reported in, "
                    f"{want.tolist()} (closed_loop.detectors returns it), got "
                    f"{np.asarray(K).tolist()}"
                )
        params, cov_scale = args
        return network_detector(
            self.name, params, cov_scale, self.model_cfg, self.vote_cfg, self.render_cfg,
            workers=self.workers, width=self.width, height=self.height,
            covariance=self.covariance,
        )  # fmt: skip


def _check_covariance(covariance) -> None:
    if covariance not in detector.COVARIANCES:
        raise ValueError(f"covariance must be one of {detector.COVARIANCES}, got {covariance!r}")


def network_detector(
    name: str,
    params,
    cov_scale,
    model_cfg,
    vote_cfg,
    render_cfg: render.RenderConfig,
    *,
    workers: int = 1,
    width: int = 640,
    height: int = 480,
    covariance: str = "reported",
) -> detector.Detector:
    """The rendered-image detector of part ``name`` (a :class:`jaxvs.detector.Detector`).

    ``init(key, scenario)`` takes a :class:`jaxvs.scenarios.Scenario` (occluders, distractor,
    condition); ``measure(state, key, T_co)`` renders frame ``state.frame`` at ``T_co`` (4, 4),
    detects, and returns keypoints ``z`` (N, 2) and ``Q`` (N, 2, 2) in the controller image
    (``width`` x ``height``, intrinsics :func:`controller_K`), ``mask`` the keypoints the voting
    accepted that land in the image. A frame where none does has ``frame_ok`` False.
    ``covariance="isotropic"`` replaces each frame's ``Q`` by :func:`jaxvs.detector.isotropic`.
    """
    _check_covariance(covariance)
    H, W = render_cfg.height, render_cfg.width
    s = float(width) / W
    if abs(s * H - height) > 1e-6:
        raise ValueError(
            f"width, height = {width}, {height} must be one scale of the render's {W} x {H}"
        )
    host = functools.partial(_host_render, name, render_cfg, int(workers))
    out_type = jax.ShapeDtypeStruct((H, W, 3), jnp.uint8)

    def init(key, scenario):
        return NetworkDetectorState(
            frame=jnp.zeros((), jnp.int32),
            seed=jax.random.randint(key, (), 0, 2**31 - 1, jnp.int32),
            occluders=scenario.occluders,
            distractor=scenario.distractor,
            adverse=jnp.asarray(scenario.adverse, bool),
        )

    def measure_active(st: NetworkDetectorState, key, T_co, active):
        o = st.occluders
        image = jax.pure_callback(
            host, out_type, T_co, st.frame, st.seed, o.centre, o.half, o.C, o.valid,
            st.distractor, st.adverse, jnp.asarray(active, bool), vmap_method="broadcast_all",
        )  # fmt: skip
        kp = voting.detect(params, image, key, model_cfg, vote_cfg, cov_scale)
        dtype = T_co.dtype
        z, Q = voting.upscale(kp.uv, kp.cov, s)
        z, Q = z.astype(dtype), Q.astype(dtype)
        ok = kp.ok & jnp.all(jnp.isfinite(z), -1) & camera.in_image(z, width, height)
        z = jnp.where(ok[:, None], z, 0.0)
        Q = jnp.where(ok[:, None, None], Q, jnp.eye(2, dtype=dtype))
        meas = detector.Measurement(z=z, Q=Q, mask=ok, frame_ok=jnp.any(ok))
        return dataclasses.replace(st, frame=st.frame + 1), meas

    def measure(st: NetworkDetectorState, key, T_co):
        return measure_active(st, key, T_co, True)

    det = detector.Detector(init=init, measure=measure, measure_active=measure_active)
    return detector.map_measurements(det, detector.isotropic) if covariance == "isotropic" else det


def detectors(
    object_names, workers: int = 1, weights: dict | None = None, covariance: str = "reported"
) -> tuple[dict, np.ndarray]:
    """Per-part ``(factory, args)`` for :func:`jaxvs.evaluation.evaluate`'s ``detectors``, and
    the controller intrinsics ``K`` (3, 3) they report in.

    ``weights`` maps a part to a weights file (default: the shipped weights). All parts' weights
    must share one camera (``K`` and image size), since one controller image serves them all.
    ``covariance``: one of :data:`jaxvs.detector.COVARIANCES` (:class:`NetworkDetector`).

    Raises:
      keypoint_net.weights.WeightsNotFoundError: a part has no weights.
      ValueError: the weights disagree on the camera, or an unknown ``covariance``.
    """
    _check_covariance(covariance)
    weights = weights or {}
    out, K_r, size = {}, None, None
    for name in object_names:
        w = _weights.load(weights.get(name, name))
        rc = w.info.get("render")
        cfg = render.RenderConfig.from_dict(rc) if rc else None
        cfg = cfg or render.RenderConfig(height=w.image_size[0], width=w.image_size[1])
        Kw = np.asarray(w.K, np.float64)
        if K_r is None:
            K_r, size = Kw, tuple(w.image_size)
        elif not np.allclose(Kw, K_r) or tuple(w.image_size) != size:
            raise ValueError(
                f"weights of {name!r} have camera {Kw.tolist()} at {w.image_size}, unlike "
                f"{object_names[0]!r}'s {K_r.tolist()} at {size}"
            )
        factory = NetworkDetector(name, w.model_cfg, w.vote_cfg, cfg, int(workers),
                                  SCALE * size[1], SCALE * size[0], covariance)  # fmt: skip
        out[name] = (factory, (w.params, jnp.float32(w.cov_scale)))
    return out, controller_K(K_r)
