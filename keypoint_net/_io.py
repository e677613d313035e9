"""Atomic file writes for the renders' cache, weights files and training checkpoints."""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable
from pathlib import Path


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Write ``path`` through ``write(tmp)`` on a temporary file beside it, then rename it.

    Readers never see a partial file, and the temporary name is this writer's own (process id
    and a random tag), so two processes writing the same file (two runs rendering the same
    cached dataset) each rename their own file instead of one renaming the other's away. The
    temporary file keeps ``path``'s last suffix (``np.savez`` appends ``.npz`` otherwise) and is
    removed if ``write`` fails.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
