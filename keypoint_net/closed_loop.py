"""The rendered closed loop: jaxvs episodes whose keypoints come from images and the network.

:func:`network_detector` is a :class:`jaxvs.detector.Detector`, so the unchanged episode engine
(:func:`jaxvs.servo.episode`, ``lax.scan`` over time, ``vmap`` over trials) runs on pixels. At
every frame of every trial it

1. renders the eye-in-hand image of the trial's scene at the true camera pose, at the
   controller's resolution (:class:`keypoint_net.scene.ServoScene`, MuJoCo, on the host through
   ``jax.pure_callback``; with ``vmap`` the callback receives the whole batch and spreads it
   over a process pool; trials whose episode has stopped are not rendered, since the engine
   discards their measurement: :attr:`jaxvs.detector.Detector.measure_active`);
2. runs the network and RANSAC voting (:func:`keypoint_net.voting.detect`) on the accelerator,
   batched over trials, on the image's box average at the network's size
   (:func:`network_view`);
3. maps the keypoints and covariances from the network's pixels to the controller's camera;
   with a second stage (``zoom``, :mod:`keypoint_net.zoom`) a second network then sees a crop
   of the full image around the part, placed by the controller's prediction or by step 2's
   detection, and its keypoints replace step 2's;
4. optionally (``refine="edges"``) refines the pose on the full image's edges from the
   controller's prediction and PnP on the keypoints (:func:`jaxvs.edges.refine`) and reports
   the keypoints of the refined pose;

and hands them to the controller as a :class:`jaxvs.detector.Measurement`. Mode ``"mbt"`` is
the model-based-tracker baseline instead: the network initialises the pose once, the edges
track it from then on (:func:`network_detector`).

The EKF's motion prior stays the velocity actually commanded (the engine's coupling); the images
follow the motion the controller caused.

Cameras. The network works at its weights' image size (240 x 320, the D435 colour camera at half
resolution, ``K_r``). The scene is rendered, and the controllers and the edge refinement run, in
the full 480 x 640 image of :func:`controller_K` (:func:`image_config`: the same field of view):
``u = s u_r + (s - 1) / 2`` with ``s = 2`` (pixel centres), covariances times ``s^2``. MuJoCo's
principal point is ``((W - 1) / 2, (H - 1) / 2)`` at either size, which is that map exactly.

Host resources. Render pools are kept per (part, image settings, workers) in a module-level
cache, like compiled programs; :func:`close_pools` frees them.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import hashlib
import multiprocessing
import os

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import camera, detector, edges, objects, pnp
from keypoint_net import crop as _crop
from keypoint_net import render, scene, voting
from keypoint_net import weights as _weights
from keypoint_net import zoom as _zoom

__all__ = [
    "NetworkDetector",
    "NetworkDetectorState",
    "network_detector",
    "network_view",
    "image_config",
    "REFINES",
    "REFINE_CFG",
    "MODES",
    "controller_K",
    "detectors",
    "render_batch",
    "close_pools",
    "SCALE",
]

SCALE = 2
"""Controller pixels per network pixel (640 x 480 controller image and renders, 320 x 240 network
input)."""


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


def _part_model(name: str, part=None) -> objects.ObjectModel:
    """The part a detector of ``name`` renders and detects: the built-in part (``part`` None),
    the user's :class:`jaxvs.objects.UserPart` loaded as ``name`` (cached: a part is loaded once
    per process), or an :class:`jaxvs.objects.ObjectModel` as it is."""
    if part is None:
        return objects.get(name)
    if isinstance(part, objects.ObjectModel):
        return part
    return _loaded(name, part)


@functools.lru_cache(maxsize=16)
def _loaded(name: str, part: objects.UserPart) -> objects.ObjectModel:
    return part.load(name)


def _scene_key(name: str, part) -> tuple:
    """What tells a render scene from another: the part's name and source (a model by its mesh
    and keypoints, which survive a trip to a render process)."""
    if isinstance(part, objects.ObjectModel):
        m = part.mesh
        digest = hashlib.sha1(np.asarray(m.vertices).tobytes())
        digest.update(np.asarray(m.faces).tobytes())
        digest.update(np.asarray(part.keypoints).tobytes())
        return (name, part.name, digest.hexdigest())
    return (name, part)


def _worker_scene(name: str, cfg_items: tuple, part=None) -> scene.ServoScene:
    key = (_scene_key(name, part), cfg_items)
    if key not in _WORKER_SCENE:
        for s in _WORKER_SCENE.values():  # one OpenGL context per process at a time
            s.close()
        _WORKER_SCENE.clear()
        cfg = dict(cfg_items)
        cfg["distance"] = tuple(cfg["distance"])
        _WORKER_SCENE[key] = scene.ServoScene(_part_model(name, part), render.RenderConfig(**cfg))
    return _WORKER_SCENE[key]


def _render_chunk(name, cfg_items, T_co, frame, params, part=None):
    sc = _worker_scene(name, cfg_items, part)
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


def render_batch(name, cfg: render.RenderConfig, T_co, frame, params, workers: int = 1, part=None):
    """Images (B, H, W, 3) uint8 of ``B`` trials: poses ``T_co`` (B, 4, 4), ``frame`` (B,),
    ``params`` a list of :class:`keypoint_net.scene.SceneParams`; ``workers`` processes.
    ``part``: for a user's part named ``name``, its :class:`jaxvs.objects.UserPart` (or an
    :class:`jaxvs.objects.ObjectModel`, sent whole to each render process: slower); None for
    the built-in part ``name``."""
    items = tuple(sorted({**dataclasses.asdict(cfg), "distance": tuple(cfg.distance)}.items()))
    B = len(T_co)
    if workers <= 1:
        return _pool(1).submit(_render_chunk, name, items, T_co, frame, params, part).result()
    n = min(workers, B)
    bounds = np.linspace(0, B, n + 1).astype(int)
    futs = [
        _pool(workers).submit(_render_chunk, name, items, T_co[a:b], frame[a:b], params[a:b], part)
        for a, b in zip(bounds[:-1], bounds[1:], strict=True)
    ]
    return np.concatenate([f.result() for f in futs])


def _host_render(
    name, cfg, workers, T_co, frame, seed, centre, half, C, valid, distractor, adv, active,
    part=None,
):  # fmt: skip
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
        img[run] = render_batch(name, cfg, T_co[run], frame[run].astype(int), params, workers, part)
    return img[0] if single else img


# --------------------------------------------------------------------------------------------
# Device side: the detector


REFINES = ("none", "edges")
"""What the network detector does with the network's keypoints (:class:`NetworkDetector`):
reports them (``"none"``) or refines the pose on the image's edges (``"edges"``,
:func:`jaxvs.edges.refine`) and reports the keypoints of the refined pose."""

MODES = ("network", "mbt")
"""The network detector's modes (:meth:`NetworkDetector.with_mode`): ``"network"`` detects in
every frame; ``"mbt"`` is a model-based edge tracker initialised once from the network."""

REFINE_CFG = edges.RefineConfig()
"""The edge refinement's settings of the rendered loop (the defaults of
:class:`jaxvs.edges.RefineConfig`); a network table records them (``refine_config``)."""


@dataclasses.dataclass(frozen=True)
class Stage2:
    """The static half of a second stage (:mod:`keypoint_net.zoom`): its network's and voting's
    configurations and the crop's; the weights' parameters and covariance scale are runtime
    arguments (:class:`NetworkDetector`)."""

    model_cfg: object
    vote_cfg: object
    crop_cfg: _crop.CropConfig


_NOT_A_POSE = np.array(
    [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, -1.0], [0, 0, 0, 1.0]]
)  # behind the camera: a start that jaxvs.edges.refine leaves out


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NetworkDetectorState:
    """The network detector's carry.

    Attributes:
      frame: () int32, the next frame's index (the scene's events and noise).
      seed: () int32, the trial's appearance seed.
      occluders, distractor, adverse: the trial's scene (:class:`jaxvs.scenarios.Scenario`).
      T_track: (4, 4) the latest trusted edge-refined pose (``"mbt"``: the tracked pose, or the
        PnP pose it was initialised at when the first refinement failed); arbitrary where not
        ``tracking``.
      tracking: () bool, ``T_track`` holds a pose.
      refine_ok: () bool, the latest frame's refinement was trusted (False without one).
      refine_rms: () the latest refinement's weighted RMS edge residual, px (inf without one).
    """

    frame: jax.Array
    seed: jax.Array
    occluders: object
    distractor: jax.Array
    adverse: jax.Array
    T_track: jax.Array
    tracking: jax.Array
    refine_ok: jax.Array
    refine_rms: jax.Array


@dataclasses.dataclass(frozen=True)
class NetworkDetector:
    """A hashable detector factory for :func:`jaxvs.evaluation.run_method`.

    ``factory(batch, K, (params, cov_scale, edge_model)) -> jaxvs.detector.Detector``: the
    weights' arrays and the part's :class:`jaxvs.edges.EdgeModel` (None where no refinement
    needs it) are runtime arguments (not constants baked into the program); everything here
    is static.

    Attributes:
      name: the part (its render scene).
      part: None for the built-in part ``name``; for a user's part named ``name``, its
        :class:`jaxvs.objects.UserPart` (or an :class:`jaxvs.objects.ObjectModel`).
      model_cfg, vote_cfg: the weights' configurations.
      render_cfg: the weights' :class:`keypoint_net.render.RenderConfig` (image size, fovy):
        the network's input; the scene is rendered at ``width`` x ``height``
        (:attr:`image_cfg`).
      workers: render processes (1: render in the calling process).
      width, height: the controller image, px (an integer multiple of the weights' size).
      covariance: the network keypoints' covariances: ``"reported"`` (the voting's, scaled;
        the paper's) or ``"isotropic"`` (:func:`jaxvs.detector.isotropic`: the frame's mean,
        no per-keypoint weights).
      refine: one of :data:`REFINES` (:func:`network_detector`).
      mode: one of :data:`MODES` (:meth:`with_mode`).
      refine_cfg: the edge refinement's :class:`jaxvs.edges.RefineConfig`.
      pnp_subsets: the refinement's extra starts: PnP on each of this many fixed subsets of
        the network's keypoints (:func:`network_detector`).
      stage2: a :class:`Stage2` (the runtime arguments then end with its parameters and
        covariance scale), or None: the full-frame network's keypoints.
    """

    name: str
    model_cfg: object
    vote_cfg: object
    render_cfg: render.RenderConfig
    workers: int = 1
    width: int = 640
    height: int = 480
    covariance: str = "reported"
    refine: str = "none"
    mode: str = "network"
    refine_cfg: edges.RefineConfig = REFINE_CFG
    pnp_subsets: int = 3
    part: objects.UserPart | objects.ObjectModel | None = None
    stage2: Stage2 | None = None

    def __post_init__(self):
        _check_options(self.covariance, self.refine, self.mode)

    @property
    def needs_edges(self) -> bool:
        """Whether the runtime arguments must hold the part's edge model."""
        return self.refine == "edges" or self.mode == "mbt"

    @property
    def image_cfg(self) -> render.RenderConfig:
        """The :class:`keypoint_net.render.RenderConfig` the scene is rendered with: the
        weights' at ``width`` x ``height``, the same field of view."""
        return image_config(self.render_cfg, self.width, self.height)

    def with_mode(self, mode: str) -> NetworkDetector:
        """This factory in ``mode`` (one of :data:`MODES`): what
        :func:`jaxvs.evaluation.run_method` asks of a detector factory for a method of
        :data:`jaxvs.evaluation.DETECTOR_MODES` (``"mbt"``)."""
        return dataclasses.replace(self, mode=mode)

    def __call__(self, batch, K, args) -> detector.Detector:
        """Raises ``ValueError`` when a concrete ``K`` is not the controller camera the keypoints
        are reported in (:func:`controller_K` of the render's; a traced ``K`` is not checked),
        or when the refinement or the mode needs an edge model that ``args`` lacks."""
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
        params, cov_scale, *rest = args
        edge_model = rest[0] if rest else None
        params2, scale2 = (rest[1], rest[2]) if len(rest) >= 3 else (None, 1.0)
        if self.stage2 is not None and params2 is None:
            raise ValueError(
                "stage2 needs the second stage's parameters and covariance scale in the runtime "
                "arguments (closed_loop.detectors(..., zoom=True))"
            )
        if self.needs_edges and edge_model is None:
            raise ValueError(
                f"refine={self.refine!r}, mode={self.mode!r} needs the part's edge model in the "
                "runtime arguments (closed_loop.detectors(..., with_edges=True))"
            )
        return network_detector(
            self.name, params, cov_scale, self.model_cfg, self.vote_cfg, self.render_cfg,
            workers=self.workers, width=self.width, height=self.height,
            covariance=self.covariance, refine=self.refine, mode=self.mode,
            edge_model=edge_model, refine_cfg=self.refine_cfg, pnp_subsets=self.pnp_subsets,
            part=self.part, stage2=self.stage2, stage2_params=params2, stage2_cov_scale=scale2,
        )  # fmt: skip


def _check_options(covariance, refine="none", mode="network") -> None:
    if covariance not in detector.COVARIANCES:
        raise ValueError(f"covariance must be one of {detector.COVARIANCES}, got {covariance!r}")
    if refine not in REFINES:
        raise ValueError(f"refine must be one of {REFINES}, got {refine!r}")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


def image_config(render_cfg: render.RenderConfig, width: int, height: int) -> render.RenderConfig:
    """``render_cfg`` (the network's input) at ``width`` x ``height``, the same field of view:
    the camera of the controller image, whose intrinsics are :func:`controller_K` of the
    network's.

    Raises:
      ValueError: ``width`` x ``height`` is not one integer multiple of the render's size, or
        (a check of the camera model) the intrinsics differ from :func:`controller_K` by more
        than 1e-6.
    """
    H, W = render_cfg.height, render_cfg.width
    s = int(width) // W
    if s < 1 or s * W != width or s * H != height:
        raise ValueError(
            f"width, height = {width}, {height} must be one integer multiple of the render's "
            f"{W} x {H}"
        )
    cfg = dataclasses.replace(render_cfg, width=int(width), height=int(height))
    # MuJoCo puts the principal point at ((W - 1) / 2, (H - 1) / 2) at any size, which is
    # controller_K's (s - 1) / 2 shift of the pixel centres.
    want = controller_K(render.camera_matrix(render_cfg), s)
    if not np.allclose(render.camera_matrix(cfg), want, rtol=0.0, atol=1e-6):
        raise ValueError(
            f"the {width} x {height} render's camera {render.camera_matrix(cfg).tolist()} is not "
            f"controller_K of the network's, {want.tolist()}"
        )
    return cfg


def network_view(image, scale: int) -> jax.Array:
    """The network's input from a controller-size image: ``image`` (..., H, W, 3) uint8
    averaged over ``scale`` x ``scale`` boxes, (..., H / scale, W / scale, 3) float32 in [0, 1]
    (grey levels / 255, not rounded). Box ``(i, j)`` covers rows ``s i .. s i + s - 1`` and
    columns ``s j .. s j + s - 1``: its centre is the full image's pixel ``s j + (s - 1) / 2``,
    as :func:`keypoint_net.voting.upscale` maps it back."""
    x = jnp.asarray(image).astype(jnp.float32)
    *lead, H, W, C = x.shape
    s = int(scale)
    if H % s or W % s:
        raise ValueError(f"image of {W} x {H} px is not a multiple of scale {s}")
    x = x.reshape(*lead, H // s, s, W // s, s, C).mean(axis=(-4, -2))
    return x / 255.0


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
    refine: str = "none",
    mode: str = "network",
    edge_model: edges.EdgeModel | None = None,
    refine_cfg: edges.RefineConfig = REFINE_CFG,
    pnp_subsets: int = 3,
    part: objects.UserPart | objects.ObjectModel | None = None,
    stage2: Stage2 | None = None,
    stage2_params=None,
    stage2_cov_scale=1.0,
) -> detector.Detector:
    """The rendered-image detector of part ``name`` (a :class:`jaxvs.detector.Detector`): the
    built-in part, or with ``part`` (a :class:`jaxvs.objects.UserPart` or an
    :class:`jaxvs.objects.ObjectModel`) the user's part so named.

    Every frame is rendered at the controller's ``width`` x ``height`` (:func:`image_config`:
    the intrinsics :func:`controller_K` of ``render_cfg``'s); the network sees its
    ``render_cfg`` size, the :func:`network_view` box average, and its keypoints are mapped
    back to the controller image (:func:`keypoint_net.voting.upscale`).

    ``init(key, scenario)`` takes a :class:`jaxvs.scenarios.Scenario` (occluders, distractor,
    condition). Every measurement has keypoints ``z`` (N, 2) and ``Q`` (N, 2, 2) in the
    controller image (px, px^2); a frame whose ``mask`` is empty has ``frame_ok`` False.

    ``mode="network"``, ``refine="none"``: ``measure(state, key, T_co)`` renders frame
    ``state.frame`` at ``T_co`` (4, 4) and detects; ``mask`` is the keypoints the voting
    accepted that land in the image. ``covariance="isotropic"`` replaces the network's ``Q``
    by :func:`jaxvs.detector.isotropic`.

    ``refine="edges"``: also ``measure_guided(state, key, T_co, prior, active)``. The pose is
    refined on the image's edges (:func:`jaxvs.edges.refine` with ``edge_model`` and
    ``refine_cfg``) from the starts: the ``prior``'s pose (where ``prior.ok``), a Cauchy-robust
    PnP (:func:`jaxvs.pnp.solve`, the :func:`jaxvs.detector.isotropic` covariances) on the
    network's keypoints, and the same PnP on each of ``pnp_subsets`` fixed subsets (subset
    ``j`` leaves out the keypoints ``i`` with ``i % pnp_subsets == j``; 0: none, 1 is refused);
    without a prior the full PnP is the first start. Where the refinement is trusted
    (:attr:`jaxvs.edges.RefineInfo.ok`) the measurement is :func:`jaxvs.edges.keypoints` of the
    refined pose, every keypoint in front of the camera and in the image; elsewhere the
    network's. ``measure`` is ``measure_guided`` without a prior.

    ``mode="mbt"`` (needs ``edge_model``; ``refine`` is unused): a model-based edge tracker,
    ViSP's classic pipeline for textureless parts. ``measure`` (the episode's first frame, a
    teach-by-showing's frames) initialises it: the network, PnP and edge refinement as above,
    the tracked pose (where ``state.tracking``) one more start. ``measure_active`` (every later
    frame) refines from the tracked pose alone, without the network. The tracked pose becomes
    the refined one where the refinement is trusted and stays otherwise (at initialisation a
    failed refinement starts the track at the PnP pose, where PnP found one); the
    measurement is :func:`jaxvs.edges.keypoints` of the refined pose, every keypoint in front
    and in the image, or none (``frame_ok`` False) where the refinement failed.

    The state records the latest refinement's ``refine_ok`` and ``refine_rms``
    (:class:`NetworkDetectorState`). Everything is fixed-shape and jittable; ``vmap`` renders
    a batch of trials in one host call.

    ``stage2`` (with ``stage2_params`` and ``stage2_cov_scale``, a second-stage weights file's:
    :mod:`keypoint_net.zoom`): the keypoints are the second stage's, on a crop of the
    controller image around the part: the window of the ``prior``'s pose where it has one (the
    filter tells the network where to look; a pose turned the wrong way still places the window
    right), else of the first stage's (the full-frame network's) Cauchy-robust PnP pose, else of
    its keypoints (:func:`keypoint_net.crop.from_keypoints`). Everything above then uses them in
    place of the full-frame network's.

    Raises:
      ValueError: an unknown ``covariance``, ``refine`` or ``mode``; ``refine="edges"`` or
        ``mode="mbt"`` without ``edge_model``; ``width`` x ``height`` not an integer multiple
        of the render's size; ``pnp_subsets`` neither 0 nor an int >= 2.
    """
    _check_options(covariance, refine, mode)
    if (refine == "edges" or mode == "mbt") and edge_model is None:
        raise ValueError(f"refine={refine!r}, mode={mode!r} needs an edge_model (edges.model)")
    is_int = isinstance(pnp_subsets, int) and not isinstance(pnp_subsets, bool)
    if not (is_int and (pnp_subsets == 0 or pnp_subsets >= 2)):
        raise ValueError(f"pnp_subsets must be 0 or an int >= 2, got {pnp_subsets!r}")
    full = image_config(render_cfg, width, height)
    s = width // render_cfg.width
    K_np = render.camera_matrix(full)
    obj_np = _part_model(name, part)
    X_np = np.asarray(obj_np.keypoints, np.float64)
    sphere = (X_np[-1], 0.5 * float(obj_np.diameter))  # the second stage's window sphere
    n = X_np.shape[0]
    subsets = np.stack([np.arange(n) % pnp_subsets != j for j in range(pnp_subsets)])
    host = functools.partial(_host_render, name, full, int(workers), part=part)
    out_type = jax.ShapeDtypeStruct((height, width, 3), jnp.uint8)

    def init(key, scenario):
        dtype = jnp.asarray(scenario.T_co).dtype
        return NetworkDetectorState(
            frame=jnp.zeros((), jnp.int32),
            seed=jax.random.randint(key, (), 0, 2**31 - 1, jnp.int32),
            occluders=scenario.occluders,
            distractor=scenario.distractor,
            adverse=jnp.asarray(scenario.adverse, bool),
            T_track=jnp.eye(4, dtype=dtype),
            tracking=jnp.zeros((), bool),
            refine_ok=jnp.zeros((), bool),
            refine_rms=jnp.full((), jnp.inf, dtype),
        )

    def image_of(st: NetworkDetectorState, T_co, active):
        o = st.occluders
        return jax.pure_callback(
            host, out_type, T_co, st.frame, st.seed, o.centre, o.half, o.C, o.valid,
            st.distractor, st.adverse, jnp.asarray(active, bool), vmap_method="broadcast_all",
        )  # fmt: skip

    def measurement(z, Q, ok, dtype) -> detector.Measurement:
        z, Q = z.astype(dtype), Q.astype(dtype)
        ok = ok & jnp.all(jnp.isfinite(z), -1) & camera.in_image(z, width, height)
        z = jnp.where(ok[:, None], z, 0.0)
        Q = jnp.where(ok[:, None, None], Q, jnp.eye(2, dtype=dtype))
        meas = detector.Measurement(z=z, Q=Q, mask=ok, frame_ok=jnp.any(ok))
        return detector.isotropic(meas) if covariance == "isotropic" else meas

    def first_stage(image, key, dtype) -> detector.Measurement:
        kp = voting.detect(params, network_view(image, s), key, model_cfg, vote_cfg, cov_scale)
        z, Q = voting.upscale(kp.uv, kp.cov, s)
        return measurement(z, Q, kp.ok, dtype)

    def from_network(image, key, dtype, prior=None) -> detector.Measurement:
        """The keypoints: the full-frame network's, or with ``stage2`` the second stage's in
        the window of ``prior`` (where ``prior.ok``) or of the first stage's detection."""
        if stage2 is None:
            return first_stage(image, key, dtype)
        k1, k2 = jax.random.split(key)
        K, X_o = consts(dtype)
        meas1 = first_stage(image, k1, dtype)
        Q1 = detector.isotropic(meas1).Q
        T1, info1 = pnp.solve(meas1.z, Q1, X_o, K, mask=meas1.mask, robust="cauchy")
        c_o, r_o = jnp.asarray(sphere[0], dtype), jnp.asarray(sphere[1], dtype)
        by_pose = _crop.from_pose(T1, c_o, r_o, K, stage2.crop_cfg)
        by_kp = _crop.from_keypoints(meas1.z, meas1.mask, stage2.crop_cfg)
        use1 = info1.ok & by_pose.ok
        win = _crop.Crop(jnp.where(use1, by_pose.A, by_kp.A), use1 | by_kp.ok)
        if prior is not None:
            by_prior = _crop.from_pose(prior.T_co.astype(dtype), c_o, r_o, K, stage2.crop_cfg)
            take = prior.ok & by_prior.ok
            win = _crop.Crop(jnp.where(take, by_prior.A, win.A), take | win.ok)
        x = _crop.sample(image, win, stage2.crop_cfg)
        kp = voting.detect(stage2_params, x, k2, stage2.model_cfg, stage2.vote_cfg,
                           stage2_cov_scale)  # fmt: skip
        z, Q = _crop.to_image(kp.uv.astype(dtype), kp.cov.astype(dtype), win)
        return measurement(z, Q, kp.ok & win.ok, dtype)

    def pnp_starts(meas: detector.Measurement, K, X_o):
        """PnP on all the network's keypoints (4, 4) and on each subset (pnp_subsets, 4, 4);
        a failed PnP is a pose behind the camera (not refined)."""
        Q = detector.isotropic(meas).Q
        bad = jnp.asarray(_NOT_A_POSE, K.dtype)

        def solve(mask):
            T, info = pnp.solve(meas.z, Q, X_o, K, mask=mask, robust="cauchy")
            return jnp.where(info.ok, T, bad), info.ok

        T_all, ok_all = solve(meas.mask)
        if pnp_subsets:
            T_sub, _ = jax.vmap(solve)(meas.mask[None] & jnp.asarray(subsets))
        else:
            T_sub = jnp.zeros((0, 4, 4), K.dtype)
        return T_all, ok_all, T_sub

    def from_pose(T, cov, ok, K, X_o) -> detector.Measurement:
        z, Q = edges.keypoints(T, cov, X_o, K)
        _, depth = detector.project_model(T, X_o, K)
        finite = jnp.all(jnp.isfinite(z), -1) & jnp.all(jnp.isfinite(Q), (-1, -2))
        m = ok & finite & (depth > 1e-3) & camera.in_image(jnp.where(finite[:, None], z, -1.0),
                                                           width, height)  # fmt: skip
        z = jnp.where(m[:, None], z, 0.0)
        Q = jnp.where(m[:, None, None], Q, jnp.eye(2, dtype=K.dtype))
        return detector.Measurement(z=z, Q=Q, mask=m, frame_ok=jnp.any(m))

    def consts(dtype):
        return jnp.asarray(K_np, dtype), jnp.asarray(X_np, dtype)

    def refine_with_network(image, key, dtype, T_first, first_ok):
        """Network, PnP starts and one refinement; ``T_first`` (where ``first_ok``) is the
        first start (and the second stage's window), the full PnP the next."""
        K, X_o = consts(dtype)
        guess = detector.Prior(T_co=T_first, P=jnp.eye(6, dtype=dtype), ok=first_ok)
        meas_n = from_network(image, key, dtype, guess)
        T_pnp, pnp_ok, T_sub = pnp_starts(meas_n, K, X_o)
        bad = jnp.asarray(_NOT_A_POSE, dtype)
        start0 = jnp.where(first_ok, T_first, T_pnp)
        others = jnp.concatenate([jnp.where(first_ok, T_pnp, bad)[None], T_sub])
        T_ref, info = edges.refine(image, start0, edge_model, K, refine_cfg, starts=others)
        return meas_n, T_pnp, pnp_ok, T_ref, info

    def recorded(st, info, T_track, tracking):
        return dataclasses.replace(
            st, frame=st.frame + 1, T_track=T_track, tracking=tracking, refine_ok=info.ok,
            refine_rms=info.rms_px.astype(st.refine_rms.dtype),
        )  # fmt: skip

    def measure_active(st: NetworkDetectorState, key, T_co, active):
        image = image_of(st, T_co, active)
        meas = from_network(image, key, T_co.dtype)
        return dataclasses.replace(st, frame=st.frame + 1), meas

    def measure_guided(st: NetworkDetectorState, key, T_co, prior, active):
        dtype = T_co.dtype
        image = image_of(st, T_co, active)
        first = prior.T_co.astype(dtype)
        meas_n, _, _, T_ref, info = refine_with_network(image, key, dtype, first, prior.ok)
        K, X_o = consts(dtype)
        meas_e = from_pose(T_ref, info.cov, info.ok, K, X_o)
        meas = jax.tree.map(lambda a, b: jnp.where(info.ok, a, b), meas_e, meas_n)
        T_track = jnp.where(info.ok, T_ref, st.T_track)
        return recorded(st, info, T_track, st.tracking | info.ok), meas

    def measure_refined(st: NetworkDetectorState, key, T_co):
        return measure_guided(st, key, T_co, detector.Prior.none(T_co.dtype), True)

    def mbt_init(st: NetworkDetectorState, key, T_co):
        dtype = T_co.dtype
        image = image_of(st, T_co, True)
        T_prev = st.T_track.astype(dtype)
        _, T_pnp, pnp_ok, T_ref, info = refine_with_network(image, key, dtype, T_prev, st.tracking)
        K, X_o = consts(dtype)
        T_track = jnp.where(info.ok, T_ref, jnp.where(pnp_ok, T_pnp, T_prev))
        st_n = recorded(st, info, T_track, st.tracking | info.ok | pnp_ok)
        return st_n, from_pose(T_ref, info.cov, info.ok, K, X_o)

    def mbt_track(st: NetworkDetectorState, key, T_co, active):
        dtype = T_co.dtype
        image = image_of(st, T_co, active)
        K, X_o = consts(dtype)
        T_prev = st.T_track.astype(dtype)
        start = jnp.where(st.tracking, T_prev, jnp.asarray(_NOT_A_POSE, dtype))
        T_ref, info = edges.refine(image, start, edge_model, K, refine_cfg)
        T_track = jnp.where(info.ok, T_ref, T_prev)
        return recorded(st, info, T_track, st.tracking), from_pose(T_ref, info.cov, info.ok, K, X_o)

    if mode == "mbt":
        return detector.Detector(init=init, measure=mbt_init, measure_active=mbt_track)
    if refine == "edges":
        return detector.Detector(
            init=init, measure=measure_refined, measure_active=None, measure_guided=measure_guided
        )

    def measure(st: NetworkDetectorState, key, T_co):
        return measure_active(st, key, T_co, True)

    return detector.Detector(init=init, measure=measure, measure_active=measure_active)


def detectors(
    object_names,
    workers: int = 1,
    weights: dict | None = None,
    covariance: str = "reported",
    refine: str = "none",
    with_edges: bool | None = None,
    zoom: bool = False,
    zoom_weights: dict | None = None,
    refine_cfg: edges.RefineConfig = REFINE_CFG,
) -> tuple[dict, np.ndarray]:
    """Per-part ``(factory, args)`` for :func:`jaxvs.evaluation.evaluate`'s ``detectors``, keyed
    by the parts' names, and the controller intrinsics ``K`` (3, 3) they report in.

    ``object_names``: the parts, each a built-in name, the path of a CAD file (the default load
    options; its name is the file's stem), a :class:`jaxvs.objects.UserPart` or an
    :class:`jaxvs.objects.ObjectModel` (:func:`jaxvs.objects.parts`; a model named as a built-in
    part is that part). ``weights`` maps a part's
    name to a weights file; by default a built-in part's are the shipped weights and a user's
    part's ``./NAME.npz``, the file ``jaxvs train-keypoints`` writes for it. A user's part must
    have the keypoints its weights were trained on (:func:`keypoint_net.weights.check_keypoints`).
    All parts' weights must share one camera (``K`` and image size), since one controller image
    serves them all. ``covariance``: one of :data:`jaxvs.detector.COVARIANCES`; ``refine``: one
    of :data:`REFINES` (:class:`NetworkDetector`). ``args`` is ``(params, cov_scale,
    edge_model)``; ``with_edges`` (default: ``refine == "edges"``) builds each part's
    :func:`jaxvs.edges.model` (host side, seconds for a fine mesh, cached), which the edge
    refinement and the ``"mbt"`` mode need; without it ``edge_model`` is None.

    ``zoom``: each part's keypoints come from its second stage (:mod:`keypoint_net.zoom`,
    :func:`network_detector`'s ``stage2``): ``zoom_weights`` maps a part's name to its
    second-stage weights file, by default ``keypoint_net/weights/zoom/NAME_zoom.npz``; they
    must be trained for the controller camera (``K`` and image size). ``args`` then ends with
    the second stage's parameters and covariance scale.

    ``refine_cfg``: the edge refinement's :class:`jaxvs.edges.RefineConfig` (default
    :data:`REFINE_CFG`; :data:`jaxvs.edges.PATHS` names the presets).

    Raises:
      keypoint_net.weights.WeightsNotFoundError: a part has no weights (the message names the
        file looked for and the ``jaxvs train-keypoints`` command that makes it).
      ValueError: the weights disagree on the camera or with a user's part's keypoints, an
        unknown part or one whose name is another's (:func:`jaxvs.objects.parts`), or an unknown
        ``covariance`` or ``refine``.
      FileNotFoundError, IsADirectoryError: a path that is no file.
    """
    _check_options(covariance, refine)
    if not isinstance(refine_cfg, edges.RefineConfig):
        raise ValueError(f"refine_cfg must be a jaxvs.edges.RefineConfig, got {refine_cfg!r}")
    with_edges = refine == "edges" if with_edges is None else bool(with_edges)
    weights = weights or {}
    sources = _sources(object_names)
    out, K_r, size, first = {}, None, None, None
    for name, part in sources:
        path = weights.get(name, name if part is None else f"{name}.npz")
        try:
            w = _weights.load(path)
        except _weights.WeightsNotFoundError as err:
            raise _weights.WeightsNotFoundError(_no_weights(name, part, path)) from err
        if part is not None:
            obj = _part_model(name, part)
            what = f"part {name!r}" + (f" ({part})" if isinstance(part, objects.UserPart) else "")
            _weights.check_keypoints(w, obj.keypoints, what)
        rc = w.info.get("render")
        cfg = render.RenderConfig.from_dict(rc) if rc else None
        cfg = cfg or render.RenderConfig(height=w.image_size[0], width=w.image_size[1])
        Kw = np.asarray(w.K, np.float64)
        if K_r is None:
            K_r, size, first = Kw, tuple(w.image_size), name
        elif not np.allclose(Kw, K_r) or tuple(w.image_size) != size:
            raise ValueError(
                f"weights of {name!r} have camera {Kw.tolist()} at {w.image_size}, unlike "
                f"{first!r}'s {K_r.tolist()} at {size}"
            )
        factory = NetworkDetector(name, w.model_cfg, w.vote_cfg, cfg, int(workers),
                                  SCALE * size[1], SCALE * size[0], covariance, refine,
                                  refine_cfg=refine_cfg, part=part)  # fmt: skip
        em = edges.model(_part_model(name, part)) if with_edges else None
        args = (w.params, jnp.float32(w.cov_scale), em)
        if zoom:
            w2 = _zoom_weights(name, (zoom_weights or {}).get(name), factory)
            if part is not None:
                _weights.check_keypoints(w2, _part_model(name, part).keypoints, f"part {name!r}")
            stage2 = Stage2(w2.model_cfg, w2.vote_cfg, _zoom.crop_config(w2))
            factory = dataclasses.replace(factory, stage2=stage2)
            args = (*args, w2.params, jnp.float32(w2.cov_scale))
        out[name] = (factory, args)
    return out, controller_K(K_r)


ZOOM_DIR = _weights.WEIGHTS_DIR / "zoom"
"""Where the shipped second-stage weights (``NAME_zoom.npz``) and their training checkpoints
(``NAME.ckpt``, :mod:`keypoint_net.train_zoom`) are."""


def _zoom_weights(name: str, path, factory: NetworkDetector):
    """Part ``name``'s second-stage weights (``path``, default :data:`ZOOM_DIR`'s), checked to
    be a second stage for the controller camera of ``factory``."""
    path = ZOOM_DIR / f"{name}_zoom.npz" if path is None else path
    try:
        w2 = _weights.load(path)
    except _weights.WeightsNotFoundError as err:
        raise _weights.WeightsNotFoundError(
            f"no second-stage weights for part {name!r} ({path}); train them with "
            f"`python -m keypoint_net.train_zoom --objects {name} --out DIR`"
        ) from err
    if not _zoom.is_zoom(w2):
        raise ValueError(f"{path} is a full-frame network, not a second stage")
    cam = factory.image_cfg
    want = render.camera_matrix(cam)
    if tuple(w2.image_size) != (cam.height, cam.width) or not np.allclose(w2.K, want, atol=1e-6):
        raise ValueError(
            f"{path} was trained for the camera {np.asarray(w2.K).tolist()} at {w2.image_size}, "
            f"not the controller's {want.tolist()} at {(cam.height, cam.width)}"
        )
    return w2


def _sources(object_names) -> list[tuple[str, object]]:
    """``(name, part)`` of each of ``object_names``: ``part`` None for a built-in part, the
    :class:`jaxvs.objects.UserPart` of a file (its path absolute: render processes may run
    elsewhere), or a user's :class:`jaxvs.objects.ObjectModel`; names checked as
    :func:`jaxvs.objects.parts` checks them (nothing is loaded here)."""
    given = list(object_names)
    out = []
    for spec in given:
        if isinstance(spec, objects.ObjectModel):
            builtin = spec.name in objects.names()
            out.append((spec.name, None if builtin else spec))
        else:
            try:
                name, part = objects.part_source(spec)
            except (ValueError, OSError) as err:
                raise type(err)(f"object_names: {err}") from None
            out.append((name, None if part is None else part.resolved()))
    names = [n.lower() for n, _ in out]
    if not out or len(set(names)) != len(names):
        objects.parts(given, what="object_names")  # raises: no part, or a name twice
    return out


def _no_weights(name: str, part, path) -> str:
    """The message of a part without weights: the file looked for and how to make it."""
    from keypoint_net.cli import _looked_for, train_command

    return (
        f"no keypoint weights for part {name!r}: {_looked_for(path)} not found; make them with "
        f"`{train_command(name, part, path)}`"
    )
