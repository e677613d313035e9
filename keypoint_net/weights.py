"""Shipped weights: one ``<object>.npz`` per part and ``manifest.json`` in ``keypoint_net/weights``.

A weights file holds the parameters (float16, flattened with ``/``-joined keys) and a JSON
``config`` entry: model and voting settings, the covariance scale from calibration, the camera
``K`` and image size of the training renders, and the training record (data seed, steps) in
``info``: for a user's part also ``mesh`` (its file) and ``mesh_options`` (the
:func:`jaxvs.objects.load` options), and (where recorded) the
model ``keypoints`` ``(N + 1, 3)`` the network was trained on, so that :func:`object_model`
rebuilds the same part and :func:`check_keypoints` refuses a part whose keypoints differ.
``manifest.json`` maps each object to its file, training record and the metrics measured by
``jaxvs eval-keypoints``. Nothing is downloaded: a missing file is an error.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from keypoint_net._io import atomic_write
from keypoint_net.model import ModelConfig
from keypoint_net.voting import VotingConfig

__all__ = ["WEIGHTS_DIR", "WeightsNotFoundError", "Weights", "save", "load", "manifest",
           "update_manifest", "object_model", "check_keypoints"]  # fmt: skip

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"


class WeightsNotFoundError(FileNotFoundError, ValueError):
    """No weights file for the requested object or path (both a FileNotFoundError and a
    ValueError, so either ``except`` catches it)."""


@dataclasses.dataclass(frozen=True)
class Weights:
    """Loaded weights: ``params`` (float32 pytree), configs, ``cov_scale``, ``K``, ``info``."""

    params: dict
    model_cfg: ModelConfig
    vote_cfg: VotingConfig
    cov_scale: float
    K: np.ndarray
    image_size: tuple[int, int]
    info: dict


def _flatten(tree, prefix=""):
    out = {}
    for k, v in tree.items():
        name = f"{prefix}/{k}" if prefix else str(k)
        if isinstance(v, dict):
            out.update(_flatten(v, name))
        else:
            out[name] = np.asarray(v)
    return out


def _unflatten(flat):
    tree: dict = {}
    for name, v in flat.items():
        node = tree
        *parents, leaf = name.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = jnp.asarray(v, jnp.float32)
    return tree


def save(path, params, model_cfg: ModelConfig, vote_cfg: VotingConfig, cov_scale: float, K,
         image_size, info: dict) -> Path:  # fmt: skip
    """Write a weights file (parameters as float16) and return its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    flat = {f"p:{k}": v.astype(np.float16) for k, v in _flatten(jax.device_get(params)).items()}
    config = {
        "model": {
            **dataclasses.asdict(model_cfg),
            "widths": list(model_cfg.widths),
            "context": list(model_cfg.context),
        },
        "voting": dataclasses.asdict(vote_cfg),
        "cov_scale": float(cov_scale),
        "K": np.asarray(K, float).tolist(),
        "image_size": [int(image_size[0]), int(image_size[1])],
        "info": info,
    }
    return atomic_write(
        path, lambda tmp: np.savez_compressed(tmp, config=np.array(json.dumps(config)), **flat)
    )


def resolve(object_or_path: str | Path) -> Path:
    """The weights file for an object name (shipped) or an explicit ``.npz`` path."""
    s = str(object_or_path)
    path = Path(s) if s.endswith(".npz") or "/" in s else WEIGHTS_DIR / f"{s.lower()}.npz"
    if not path.is_file():
        raise WeightsNotFoundError(
            f"weights not found: {path} (object_or_path={s!r}); train them with "
            f"`jaxvs train-keypoints --object NAME` or pass an existing .npz file"
        )
    return path


def load(object_or_path: str | Path) -> Weights:
    """Load shipped weights by object name (``"gear"``) or a weights file path.

    Raises:
      WeightsNotFoundError: no such file (a ``FileNotFoundError`` and a ``ValueError``).
      ValueError: the file is not a keypoint_net weights file.
    """
    path = resolve(object_or_path)
    try:
        with np.load(path) as z:
            config = json.loads(str(z["config"]))
            flat = {k[2:]: z[k] for k in z.files if k.startswith("p:")}
    except (KeyError, OSError, ValueError) as err:
        raise ValueError(f"{path} is not a keypoint_net weights file: {err}") from err
    m = config["model"]
    # A file without ``context`` holds a network of one dilation-2 block at stride 16 (its widths
    # as stored).
    model_cfg = ModelConfig(
        **{**m, "widths": tuple(m["widths"]), "context": tuple(m.get("context", (2,)))}
    )
    return Weights(
        params=_unflatten(flat),
        model_cfg=model_cfg,
        vote_cfg=VotingConfig(**config["voting"]),
        cov_scale=float(config["cov_scale"]),
        K=np.asarray(config["K"]),
        image_size=tuple(config["image_size"]),
        info=config["info"],
    )


def check_keypoints(w: Weights, keypoints, what: str = "the part") -> None:
    """Raise ValueError unless the model keypoints ``keypoints`` (N + 1, 3), m, are those the
    weights ``w`` detect: as many as the network's outputs and, where the file records them
    (``info["keypoints"]``), the same points (to 1 micrometre)."""
    X = np.asarray(keypoints, np.float64)
    n = w.model_cfg.n_keypoints
    if X.ndim != 2 or X.shape[0] != n:
        raise ValueError(
            f"the weights detect {n} keypoints but {what} has {X.shape[0]}: train them for this "
            "part (its --keypoints/n_keypoints and units must be the ones used in training)"
        )
    trained = w.info.get("keypoints")
    if trained is not None:
        trained = np.asarray(trained, np.float64)
        diff = np.abs(trained - X).max() if trained.shape == X.shape else np.inf
        if not diff <= 1e-6:
            raise ValueError(
                f"the keypoints of {what} differ from those the weights were trained on (by up "
                f"to {diff * 1e3:.3g} mm): its mesh file or load options (units, keypoints) "
                f"changed since training (recorded: mesh {w.info.get('mesh')!r}, options "
                f"{w.info.get('mesh_options')})"
            )


def object_model(w: Weights, name: str | None = None):
    """The :class:`jaxvs.objects.ObjectModel` the weights ``w`` were trained for: the built-in
    part, or the user's part rebuilt from ``info["mesh"]`` and ``info["mesh_options"]``, named
    ``name`` (default ``info["object"]``), checked by :func:`check_keypoints`.

    Raises:
      ValueError: the rebuilt part's keypoints are not the trained ones (the mesh file changed).
      FileNotFoundError: the recorded mesh file is gone.
    """
    from keypoint_net import data

    name = w.info.get("object") if name is None else name
    part = data.mesh_of(w.info)
    obj = data.part(name, part)
    check_keypoints(w, obj.keypoints, f"part {name!r}" + ("" if part is None else f" ({part})"))
    return obj


def manifest(directory: str | Path = WEIGHTS_DIR) -> dict:
    """The manifest (``{}`` if none)."""
    path = Path(directory) / "manifest.json"
    return json.loads(path.read_text()) if path.exists() else {}


def update_manifest(name: str, entry: dict, directory: str | Path = WEIGHTS_DIR) -> Path:
    """Merge ``entry`` into the manifest's record for ``name`` and write it."""
    path = Path(directory) / "manifest.json"
    man = manifest(directory)
    man[name] = {**man.get(name, {}), **entry}
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(man, indent=1, sort_keys=True) + "\n"
    return atomic_write(path, lambda tmp: tmp.write_text(text))
