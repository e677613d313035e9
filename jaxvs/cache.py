"""The one place jaxvs keeps what it can remake: compiled programs and keypoint renders.

Everything lives under one folder, ``$JAXVS_CACHE_DIR`` (default ``~/.cache/jaxvs``):

- ``xla/``: JAX's persistent compilation cache (:func:`enable`), the programs that took a second
  or more to compile; later runs of ``jaxvs evaluate``, the experiments and your scripts load them
  instead of compiling. It grows with every new configuration (part count, trials per chunk,
  episode length, method options, dtype): ``jaxvs evaluate`` at its defaults keeps about 12 MB,
  the test suite's every-program cache about 150 MB.
- ``keypoints/``: the keypoint network's rendered training data and run folders
  (``keypoint_net``): each dataset is kept until deleted, about 150 kB a render at 240x320 (a
  4000-render training set of one part is about 0.6 GB).

Either may be deleted at any time (``jaxvs cache --clear``): it is rebuilt on demand. The test
suite points ``$JAXVS_CACHE_DIR`` at a folder of its own in the system's temporary directory.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

__all__ = ["ENV", "KINDS", "clear", "enable", "enable_compilation_cache", "path", "root", "usage"]

ENV = "JAXVS_CACHE_DIR"
"""The environment variable naming the cache's folder."""

KINDS = ("xla", "keypoints")
"""The cache's sub-folders: compiled programs and keypoint renders."""


def root() -> Path:
    """The cache's folder: ``$JAXVS_CACHE_DIR``, else ``~/.cache/jaxvs``."""
    value = os.environ.get(ENV)
    return Path(value).expanduser() if value else Path.home() / ".cache" / "jaxvs"


def path(kind: str) -> Path:
    """The folder of one of :data:`KINDS` under :func:`root` (not created here).

    Raises:
      ValueError: ``kind`` is not one of :data:`KINDS`.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {list(KINDS)}, got {kind!r}")
    return root() / kind


def enable(min_compile_seconds: float = 1.0) -> Path | None:
    """Turn on JAX's persistent compilation cache in ``path("xla")`` for this process.

    Programs that compile faster than ``min_compile_seconds`` are not kept, unless JAX's own
    ``$JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` is set (it is then left as set). Call it
    before the first compile; a second call changes nothing. Returns the folder, or None when it
    cannot be created (a read-only home): every run then compiles, nothing fails.

    Raises:
      ValueError: ``min_compile_seconds`` negative or not finite.
    """
    import math

    import jax

    if not (math.isfinite(min_compile_seconds) and min_compile_seconds >= 0):
        raise ValueError(f"min_compile_seconds must be finite and >= 0, got {min_compile_seconds}")
    folder = path("xla")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_seconds))
    return folder


def enable_compilation_cache() -> None:
    """:func:`enable` at its defaults, returning nothing: the persistent XLA cache that the
    ``jaxvs`` commands, the experiments and the test suite turn on before their first compile."""
    enable()


def usage() -> dict[str, int]:
    """Bytes held by each of :data:`KINDS` (0 for a folder that does not exist)."""
    out = {}
    for kind in KINDS:
        folder = path(kind)
        out[kind] = sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())
    return out


def clear(kinds=KINDS) -> list[Path]:
    """Delete the folders of ``kinds`` (a sequence of :data:`KINDS`); returns those deleted.

    Raises:
      ValueError: an unknown kind (nothing is deleted then).
    """
    folders = [path(k) for k in kinds]  # all checked before anything goes
    gone = []
    for folder in folders:
        if folder.exists():
            shutil.rmtree(folder)
            gone.append(folder)
    return gone
