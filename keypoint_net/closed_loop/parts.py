"""Network detectors of named parts: :func:`detectors` loads each part's weights (and second
stage), checks them against the part and the one controller camera, and returns the factories
and runtime arguments that :func:`jaxvs.evaluation.evaluate` takes (``jaxvs evaluate --detector
network``)."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxvs import edges, objects
from keypoint_net import render
from keypoint_net import weights as _weights
from keypoint_net import zoom as _zoom
from keypoint_net.closed_loop.cameras import SCALE, controller_K
from keypoint_net.closed_loop.factory import NetworkDetector
from keypoint_net.closed_loop.options import REFINE_CFG, Stage2, check_options
from keypoint_net.closed_loop.pools import part_model

__all__ = ["detectors", "ZOOM_DIR"]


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
    check_options(covariance, refine)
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
            obj = part_model(name, part)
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
        em = edges.model(part_model(name, part)) if with_edges else None
        args = (w.params, jnp.float32(w.cov_scale), em)
        if zoom:
            w2 = _zoom_weights(name, (zoom_weights or {}).get(name), factory)
            if part is not None:
                _weights.check_keypoints(w2, part_model(name, part).keypoints, f"part {name!r}")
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
