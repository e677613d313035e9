"""What a persistent XLA cache holds: its programs, grouped by name, with the compile time that JAX
recorded for each (whole seconds, truncated: a program that took under a second counts 0),
largest first.

Point it at the test suite's cache after a cold run to see where the compile time goes::

    python -m benchmarks.compile_inventory [CACHE_DIR] [--top 30]

``CACHE_DIR`` defaults to the test suite's (``jaxvs-test-cache/xla`` in the system's temporary
folder, or ``$JAXVS_CACHE_DIR/xla``). The recorded times come from JAX's
own cache entries (``jax._src.compilation_cache``, a private module: this is a developer's tool,
not part of the library); an entry that cannot be read is counted and skipped.
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import sys
import tempfile

_NAME = re.compile(r"-[0-9a-f]{64}-cache$")


def inventory(cache_dir: str) -> tuple[list[tuple[float, str]], int]:
    """``([(seconds, program name), ...], unreadable entries)`` of ``cache_dir``."""
    from jax._src import compilation_cache as cc

    rows, bad = [], 0
    for f in sorted(os.listdir(cache_dir)):
        if not f.endswith("-cache"):
            continue
        with open(os.path.join(cache_dir, f), "rb") as fh:
            blob = fh.read()
        try:  # as JAX writes them: compressed (executable, seconds)
            _, seconds = cc.extract_executable_and_time(cc.decompress_executable(blob))
        except Exception:
            bad += 1
            continue
        rows.append((float(seconds), _NAME.sub("", f)))
    return rows, bad


def main(argv=None) -> int:
    root = os.environ.get(
        "JAXVS_CACHE_DIR", os.path.join(tempfile.gettempdir(), "jaxvs-test-cache")
    )
    default = os.path.join(root, "xla")
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cache_dir", nargs="?", default=default)
    p.add_argument("--top", type=int, default=30, help="program names to list")
    args = p.parse_args(argv)
    if not os.path.isdir(args.cache_dir):
        print(f"error: cache_dir {args.cache_dir!r} is not a folder", file=sys.stderr)
        return 2
    rows, bad = inventory(args.cache_dir)
    total = sum(t for t, _ in rows)
    print(f"{args.cache_dir}: {len(rows)} programs, {total:.0f} s of recorded compile time")
    if bad:
        print(f"({bad} entries could not be read)")
    by_name = collections.defaultdict(lambda: [0, 0.0])
    for t, name in rows:
        by_name[name][0] += 1
        by_name[name][1] += t
    print(f"{'seconds':>9} {'programs':>8}  name")
    for name, (n, t) in sorted(by_name.items(), key=lambda kv: -kv[1][1])[: args.top]:
        print(f"{t:9.0f} {n:8d}  {name}")
    for lo in (5.0, 1.0):
        sel = [t for t, _ in rows if t >= lo]
        print(f">= {lo:g} s: {len(sel)} programs, {sum(sel):.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
