"""A/B of the EKF episode between two source trees, in one process, with interleaved calls.

Each tree's ``jaxvs`` and ``benchmarks`` packages are imported in turn (module objects stay alive
after they leave ``sys.modules``, so each compiled program keeps its own code); the same trials
are run by both, the final poses compared, and the calls alternated (ABBA) so that the machine's
drift hits both equally. Make the second tree with ``git worktree add /tmp/base HEAD``.

Run: ``python benchmarks/ab_episode.py /tmp/base . [--trials 1024] [--rounds 8]``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time


def load(tree: str, trials: int, steps: int):
    for name in [m for m in sys.modules if m.split(".")[0] in ("jaxvs", "benchmarks")]:
        del sys.modules[name]
    sys.path.insert(0, tree)
    try:
        be = importlib.import_module("benchmarks.bench_episode")
        servo = importlib.import_module("jaxvs.servo")
    finally:
        sys.path.pop(0)
    if not be.__file__.startswith(tree):
        raise RuntimeError(f"{tree}: imported {be.__file__} instead")
    X_o, K, tr, noise = be.setup(trials)
    run, _, _ = be.make_run("ekf", X_o, K, noise, servo.EpisodeConfig(steps=steps))
    return run, tr


def main(argv=None) -> int:
    import jax
    import numpy as np

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("trees", nargs=2, help="two source trees (folders holding jaxvs/)")
    p.add_argument("--trials", type=int, default=1024)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--rounds", type=int, default=8)
    a = p.parse_args(argv)
    trees = [os.path.abspath(t) for t in a.trees]
    key = jax.random.PRNGKey(3)
    runs, outs = {}, {}
    for t in trees:
        run, tr = load(t, a.trials, a.steps)
        t0 = time.perf_counter()
        outs[t] = jax.block_until_ready(run(key, tr))
        print(f"{t}: compile + first call {time.perf_counter() - t0:.1f} s")
        runs[t] = (run, tr)
    d = np.abs(np.asarray(outs[trees[0]].T_co) - np.asarray(outs[trees[1]].T_co)).max()
    print(f"largest difference of the recorded poses: {d:.2e}")
    ts = {t: [] for t in trees}
    for r in range(a.rounds):
        for t in trees if r % 2 == 0 else trees[::-1]:
            run, tr = runs[t]
            t0 = time.perf_counter()
            jax.block_until_ready(run(key, tr))
            ts[t].append(time.perf_counter() - t0)
    for t in trees:
        m = float(np.median(ts[t]))
        print(
            f"{t}: median {m:.3f} s per call = {a.trials / m:.0f} episodes/s (min {min(ts[t]):.3f} s)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
