"""The network detector: :func:`network_detector` makes a :class:`jaxvs.detector.Detector` of
rendered images and the trained network; :class:`NetworkDetector` is its hashable factory for
:func:`jaxvs.evaluation.run_method` (static settings; the weights' arrays are runtime arguments).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import detector, edges, objects
from keypoint_net import render
from keypoint_net.closed_loop import frames, mbt
from keypoint_net.closed_loop.cameras import controller_K, image_config
from keypoint_net.closed_loop.options import REFINE_CFG, Stage2, check_options, initial_state
from keypoint_net.closed_loop.pools import host_render, part_model

__all__ = ["NetworkDetector", "network_detector"]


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
        check_options(self.covariance, self.refine, self.mode)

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
    check_options(covariance, refine, mode)
    if (refine == "edges" or mode == "mbt") and edge_model is None:
        raise ValueError(f"refine={refine!r}, mode={mode!r} needs an edge_model (edges.model)")
    is_int = isinstance(pnp_subsets, int) and not isinstance(pnp_subsets, bool)
    if not (is_int and (pnp_subsets == 0 or pnp_subsets >= 2)):
        raise ValueError(f"pnp_subsets must be 0 or an int >= 2, got {pnp_subsets!r}")
    full = image_config(render_cfg, width, height)
    s = width // render_cfg.width
    K_np = render.camera_matrix(full)
    obj_np = part_model(name, part)
    X_np = np.asarray(obj_np.keypoints, np.float64)
    sphere = (X_np[-1], 0.5 * float(obj_np.diameter))  # the second stage's window sphere
    n = X_np.shape[0]
    subsets = np.stack([np.arange(n) % pnp_subsets != j for j in range(pnp_subsets)])
    host = functools.partial(host_render, name, full, int(workers), part=part)
    out_type = jax.ShapeDtypeStruct((height, width, 3), jnp.uint8)

    c = frames.Setup(
        params=params, cov_scale=cov_scale, model_cfg=model_cfg, vote_cfg=vote_cfg, scale=s,
        width=width, height=height, covariance=covariance, K=K_np, X=X_np, sphere=sphere,
        subsets=subsets, pnp_subsets=pnp_subsets, edge_model=edge_model, refine_cfg=refine_cfg,
        stage2=stage2, stage2_params=stage2_params, stage2_cov_scale=stage2_cov_scale,
        host=host, out_type=out_type,
    )  # fmt: skip
    bind = functools.partial
    if mode == "mbt":
        return detector.Detector(
            init=initial_state, measure=bind(mbt.mbt_init, c),
            measure_active=bind(mbt.mbt_track, c),
        )  # fmt: skip
    if refine == "edges":
        return detector.Detector(
            init=initial_state, measure=bind(frames.measure_refined, c), measure_active=None,
            measure_guided=bind(frames.measure_guided, c),
        )  # fmt: skip
    return detector.Detector(
        init=initial_state, measure=bind(frames.measure, c),
        measure_active=bind(frames.measure_active, c),
    )  # fmt: skip
