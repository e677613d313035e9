"""Benchmark of keypoint_net: network + RANSAC voting per frame, and rendering throughput.

Printed:

(a) frames/s of the jitted ``voting.detect`` (network and voting, one image per call, timed
    with ``block_until_ready`` after warm-up) at 240x320 and 480x640, and of the network and
    the voting alone, with the shipped gear weights (the network is fully convolutional, so the
    same parameters run at any size that is a multiple of 16);
(b) rendering throughput of ``keypoint_net.render.Renderer.sample`` in one process (a sample is
    two segmentation passes, one RGB pass and the randomisation and post-processing), and of a
    bare RGB pass.

Targets: >= 10 fps at 240x320 on a 2-core CPU, >= 100 fps at 480x640 on one H100.
Run from the repository root: ``python -m benchmarks.bench_keypoints [--frames 20]``.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from keypoint_net import model, render, voting, weights  # noqa: E402


def _rate(fn, frames: int) -> float:
    jax.block_until_ready(fn(0))
    jax.block_until_ready(fn(1))
    t = time.perf_counter()
    for i in range(frames):
        jax.block_until_ready(fn(i))
    return frames / (time.perf_counter() - t)


def _bench_size(w, h: int, wd: int, frames: int) -> tuple[float, float, float]:
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.integers(0, 255, (h, wd, 3), dtype=np.uint8))
    det = jax.jit(lambda x, k: voting.detect(w.params, x, k, w.model_cfg, w.vote_cfg))
    net = jax.jit(lambda x: model.apply(w.params, x, w.model_cfg))
    out = net(x)
    seg = jnp.ones_like(out.seg)  # every pixel foreground: the voting's worst case
    vote = jax.jit(lambda k, s, v: voting.vote(k, s, v, w.vote_cfg))
    f_all = _rate(lambda i: det(x, jax.random.PRNGKey(i)), frames)
    f_net = _rate(lambda i: net(x), frames)
    f_vote = _rate(lambda i: vote(jax.random.PRNGKey(i), seg, out.vectors), frames)
    return f_all, f_net, f_vote


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--sizes", nargs="+", default=["240x320", "480x640"])
    ap.add_argument("--object", default="gear")
    ap.add_argument("--renders", type=int, default=30)
    ap.add_argument("--weights", default=None, help="weights file (default: the shipped ones)")
    args = ap.parse_args(argv)
    w = weights.load(args.weights or args.object)
    dev = jax.devices()[0]
    print(f"keypoint_net benchmark: {dev.platform} {dev.device_kind}, {os.cpu_count()} CPUs, "
          f"{platform.processor() or platform.machine()}, jax {jax.__version__}, "
          f"{model.n_params(w.params)} parameters")  # fmt: skip
    print(f"{'size':>9s} {'net+vote fps':>13s} {'net fps':>8s} {'vote fps':>9s}")
    for size in args.sizes:
        h, wd = map(int, size.split("x"))
        f_all, f_net, f_vote = _bench_size(w, h, wd, args.frames)
        print(f"{size:>9s} {f_all:13.1f} {f_net:8.1f} {f_vote:9.1f}")

    cfg = render.RenderConfig()
    with render.Renderer(args.object, cfg) as r:
        r.sample(0, 0)
        t = time.perf_counter()
        for i in range(args.renders):
            r.sample(1, i)
        fps = args.renders / (time.perf_counter() - t)
        t = time.perf_counter()
        for _ in range(args.renders):
            r._render(False, r.opt_all)
        raw = args.renders / (time.perf_counter() - t)
    print(f"rendering {cfg.height}x{cfg.width}, one process: {fps:.1f} samples/s "
          f"(bare RGB pass: {raw:.1f} frames/s)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
