"""Image frames: the image detector (a :mod:`jaxvs.plugins` plugin's, keypoint_net's) and the
edge refinement of its keypoints (``jaxvs serve --refine edges``, :mod:`jaxvs.edges`).

jaxvs imports no detector package: :func:`load_image_detector` asks the registration point for
the plugin that provides ``image_detector`` (``plugins.provider("image_detector")``).
"""

from __future__ import annotations

import numpy as np

from jaxvs import plugins, xla_options
from jaxvs.interfaces.bridge.config import DTYPE, ServoConfig, model_keypoints, part
from jaxvs.interfaces.bridge.fields import ProtocolError

__all__ = [
    "ImageDetectorUnavailable",
    "load_image_detector",
    "detect",
    "check_refine_camera",
    "EdgeRefiner",
    "edge_refiner",
]


class ImageDetectorUnavailable(RuntimeError):
    """Image frames cannot be served (no plugin with an image detector, or it has no weights)."""


def load_image_detector(object_name: str, weights: str | None = None, mesh=None):
    """``detect(image (H, W, 3) uint8) -> (z (N, 2), Q (N, 2, 2), mask (N,))`` of the plugin
    that provides ``image_detector`` (:func:`jaxvs.plugins.provider`; keypoint_net's).

    Calls its ``image_detector(object_name, weights=weights)``, with ``mesh=`` (a user's part as
    :class:`ServoConfig` holds it, as a :class:`jaxvs.objects.UserPart`) only when given: the
    detector refuses weights trained for other keypoints than the part's.

    Raises:
      ImageDetectorUnavailable: no plugin provides one, the plugins cannot be loaded, or the
        plugin's factory raised (missing weights, an unknown object, other keypoints); the
        message says why.
    """
    try:
        plugin = plugins.provider("image_detector")
    except plugins.PluginUnavailable as err:
        raise ImageDetectorUnavailable(
            f"image frames need an image detector: {err}; send keypoints instead"
        ) from None
    except Exception as err:  # a plugin that fails to load: serve keypoint frames regardless
        raise ImageDetectorUnavailable(
            f"image frames need an image detector, and the jaxvs plugins could not be loaded "
            f"({type(err).__name__}: {err}); send keypoints instead"
        ) from None
    try:
        if mesh is None:
            return plugin.image_detector(object_name, weights=weights)
        return plugin.image_detector(object_name, weights=weights, mesh=part(mesh))
    except Exception as err:  # missing weights, unknown object, other keypoints, ...
        raise ImageDetectorUnavailable(
            f"{plugin.name} could not load a detector for {object_name!r}: {err}"
        ) from None


def detect(image_detector, image, n: int):
    """``(z (n, 2), Q (n, 2, 2), mask (n,))`` float64 of ``image_detector(image)``; a keypoint
    with a non-finite position or covariance is masked out (then ``z = 0``, ``Q = I``).

    Raises:
      ProtocolError: the detector refused the image (``image``), e.g. a size the network was not
        trained for.
    """
    try:
        z, Q, mask = image_detector(image)
    except ValueError as err:
        raise ProtocolError("image", f"the keypoint detector refused it: {err}") from None
    z = np.asarray(z, np.float64).reshape(n, 2)
    Q = np.asarray(Q, np.float64).reshape(n, 2, 2)
    mask = np.asarray(mask, bool).reshape(n)
    ok = np.all(np.isfinite(z), -1) & np.all(np.isfinite(Q), (-1, -2))
    mask = mask & ok
    z = np.where(mask[:, None], z, 0.0)
    Q = np.where(mask[:, None, None], Q, np.eye(2))
    return z, Q, mask


_PNP_SUBSETS = 3  # as keypoint_net.closed_loop.NetworkDetector.pnp_subsets
_NOT_A_POSE = np.array(
    [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, -1.0], [0, 0, 0, 1.0]], DTYPE
)  # behind the camera: a start that jaxvs.edges.refine leaves out


def check_refine_camera(cfg: ServoConfig) -> None:
    """With edge refinement the image is searched at ``K``: ``K`` must be the intrinsics of the
    ``width`` x ``height`` image the client sends, whose principal point lies in the middle half
    of it (the check :func:`jaxvs.edges.refine` makes of a concrete ``K``)."""
    cx, cy = cfg.K[0][2], cfg.K[1][2]
    w, h = cfg.width, cfg.height
    if not (0.25 * w <= cx <= 0.75 * w and 0.25 * h <= cy <= 0.75 * h):
        raise ProtocolError(
            "K",
            f"with edge refinement (refine 'edges') K must be the intrinsics of the {w}x{h} "
            f"images the client sends: its principal point ({cx:g}, {cy:g}) must lie in the "
            f"middle half of the image, [{0.25 * w:g}, {0.75 * w:g}] x [{0.25 * h:g}, "
            f"{0.75 * h:g}]",
        )


class EdgeRefiner:
    """The edge refinement of one part's image frames, float32 (what
    ``keypoint_net.closed_loop``'s ``refine="edges"`` does in the rendered loop).

    From an image frame's network keypoints and the controller's prediction for the frame
    (:attr:`jaxvs.servo.Controller.prior`, where it has one), :meth:`__call__` refines the pose
    on the image's edges (:func:`jaxvs.edges.refine`, default :class:`jaxvs.edges.RefineConfig`)
    from the starts: the prediction's pose, a Cauchy-robust PnP (:func:`jaxvs.pnp.solve`, the
    :func:`jaxvs.detector.isotropic` covariances) on the network's keypoints, and the same PnP
    on each of three fixed subsets of them (subset ``j`` leaves out the keypoints ``i`` with
    ``i % 3 == j``); without a prediction the full PnP is the first start. Where the refinement
    is trusted (:attr:`jaxvs.edges.RefineInfo.ok`) the keypoints are
    :func:`jaxvs.edges.keypoints` of the refined pose (every keypoint in front of the camera
    and inside the image; the rest masked), else the network's unchanged.

    The part's :func:`jaxvs.edges.model` is built once, on the host (:func:`edge_refiner`); one
    program per image size, compiled by :meth:`warm_up` when the server is configured; ``K``
    is a traced argument (a ``configure`` of the intrinsics does not recompile).
    """

    def __init__(self, object_name: str, mesh=None, refine_cfg=None):
        import jax
        import jax.numpy as jnp

        from jaxvs.estimation import edges, pnp
        from jaxvs.sensing import camera, detector, objects

        user = part(mesh)
        obj = objects.get(object_name) if user is None else user.load(object_name)
        self.object = object_name
        self.cfg = edges.RefineConfig() if refine_cfg is None else refine_cfg
        self.edge_model = edges.model(obj, dtype=jnp.float32)
        X_o = jnp.asarray(model_keypoints(object_name, mesh))
        n = int(X_o.shape[0])
        subsets = jnp.asarray(np.stack([np.arange(n) % _PNP_SUBSETS != j
                                        for j in range(_PNP_SUBSETS)]))  # fmt: skip
        cfg = self.cfg
        self._sizes: set[tuple[int, int]] = set()

        def run(image, z, Q, mask, K, T_prior, prior_ok, em):
            height, width = image.shape[:2]
            dtype = z.dtype
            Q_iso = detector.isotropic(detector.Measurement.create(z, Q, mask=mask)).Q
            bad = jnp.asarray(_NOT_A_POSE, dtype)

            def solve(m):
                T, info = pnp.solve(z, Q_iso, X_o, K, mask=m, robust="cauchy")
                return jnp.where(info.ok, T, bad)

            T_pnp = solve(mask)
            T_sub = jax.vmap(solve)(mask[None] & subsets)
            start0 = jnp.where(prior_ok, T_prior, T_pnp)
            others = jnp.concatenate([jnp.where(prior_ok, T_pnp, bad)[None], T_sub])
            T_ref, info = edges.refine(image, start0, em, K, cfg, starts=others)
            z_e, Q_e = edges.keypoints(T_ref, info.cov, X_o, K)
            _, depth = detector.project_model(T_ref, X_o, K)
            finite = jnp.all(jnp.isfinite(z_e), -1) & jnp.all(jnp.isfinite(Q_e), (-1, -2))
            inside = camera.in_image(jnp.where(finite[:, None], z_e, -1.0), width, height)
            m_e = finite & (depth > 1e-3) & inside
            z_e = jnp.where(m_e[:, None], z_e, 0.0)
            Q_e = jnp.where(m_e[:, None, None], Q_e, jnp.eye(2, dtype=dtype))
            ok = info.ok
            return (
                jnp.where(ok, z_e, z),
                jnp.where(ok, Q_e, Q),
                jnp.where(ok, m_e, mask),
                ok,
                info.rms_px,
                T_ref,
            )

        self._run = jax.jit(run, compiler_options=xla_options.compiler_options())

    def __call__(self, image, z, Q, mask, K, prior=None) -> tuple:
        """``(z, Q, mask, refined, rms_px, T_co)``: the keypoints to use, whether they are the
        refined pose's, the refinement's weighted RMS edge residual (px, inf without one) and
        its pose; ``prior`` an optional ``(T_co (4, 4), ok)`` first start."""
        T_p, ok_p = (np.eye(4), False) if prior is None else prior
        out = self._run(
            np.asarray(image, np.uint8),
            np.asarray(z, DTYPE),
            np.asarray(Q, DTYPE),
            np.asarray(mask, bool),
            np.asarray(K, DTYPE),
            np.asarray(T_p, DTYPE),
            np.asarray(ok_p, bool),
            self.edge_model,
        )
        z, Q, mask, ok, rms, T = (np.asarray(a) for a in out)
        return (z.astype(np.float64), Q.astype(np.float64), mask.astype(bool), bool(ok),
                float(rms), T.astype(np.float64))  # fmt: skip

    def warm_up(self, cfg: ServoConfig) -> None:
        """Compile the program for ``cfg``'s image size now (once per size)."""
        size = (cfg.width, cfg.height)
        if size in self._sizes:
            return
        n = len(model_keypoints(cfg.object, cfg.mesh))
        self(np.zeros((cfg.height, cfg.width, 3), np.uint8), np.zeros((n, 2)),
             np.broadcast_to(np.eye(2), (n, 2, 2)), np.zeros(n, bool), cfg.K)  # fmt: skip
        self._sizes.add(size)


# Edge models and refinement programs per (object, mesh, settings), shared by the servers of a
# process.
_REFINERS: dict[tuple, EdgeRefiner] = {}


def edge_refiner(cfg: ServoConfig, refine_cfg=None) -> EdgeRefiner:
    """The :class:`EdgeRefiner` of ``cfg``'s part with ``refine_cfg`` (a
    :class:`jaxvs.edges.RefineConfig`, None: its defaults), made once per process."""
    from jaxvs.estimation import edges

    # None and an explicit RefineConfig() are one setting: one edge model, one program.
    key = (cfg.object, part(cfg.mesh), edges.RefineConfig() if refine_cfg is None else refine_cfg)
    if key not in _REFINERS:
        _REFINERS[key] = EdgeRefiner(cfg.object, cfg.mesh, refine_cfg)
    return _REFINERS[key]
