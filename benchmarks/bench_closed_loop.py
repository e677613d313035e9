"""Benchmark of the rendered closed loop: frames per second of EKF-PBVS on rendered images.

For each batch size: one jitted ``servo.run`` of ``--steps`` frames over ``batch`` trials of
``gear`` (normal and adverse scenes alternating) on the free camera, with
:func:`keypoint_net.closed_loop.network_detector` (MuJoCo render on the host, network and voting
on the default device); timed after a first call that compiles. Beside it, in the same process
and with the same shapes: the render alone (``render_batch``), the network and voting alone
(jitted ``voting.detect`` on the rendered images), and the same episode with the synthetic scene
detector (the engine without perception), and the episode with the edge refinement in the loop
(``refine="edges"``: :mod:`jaxvs.edges` on every frame, started from the filter's prior and the
network's PnP). Rates in frames (trial-steps) per second.

Run from the repository root: ``python -m benchmarks.bench_closed_loop [--batch 1 64 1024]
[--steps 30] [--workers 16]`` (see benchmarks/README.md).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.bench_step import machine
from jaxvs import evaluation, servo
from keypoint_net import closed_loop, scene, voting

TARGET_HZ = 30.0  # the target: one trial on one H100
OBJECT = "gear"


def _batch(n, K):
    b = evaluation.make_batch(jax.random.PRNGKey(0), [OBJECT], ["normal", "adverse"],
                              max(1, (n + 1) // 2), K=K)  # fmt: skip
    return jax.tree.map(lambda x: x[:n], b)


def _best(fn, calls):
    ts = []
    for _ in range(calls):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return min(ts), float(np.median(ts))


def bench(n, steps, workers, calls, weights=None):
    dets, K = closed_loop.detectors([OBJECT], workers=workers,
                                    weights={OBJECT: weights} if weights else None)  # fmt: skip
    factory, args = dets[OBJECT]
    Kj = jnp.asarray(K, jnp.float32)
    b = _batch(n, K)
    cfg = servo.EpisodeConfig(steps=steps)
    world = evaluation.make_world("free", cfg.dt)

    def runner(make_det):
        def one(key, bb, a):
            ctrl = servo.make_controller("ekf", bb.X_o, Kj, cfg.dt, **evaluation.METHODS["ekf"][1])
            return servo.episode(key, bb.scenario, world, make_det(bb, Kj, a), ctrl, cfg).v

        return jax.jit(jax.vmap(one, in_axes=(0, 0, None)))

    keys = jax.random.split(jax.random.PRNGKey(1), n)
    net = runner(factory)
    t0 = time.perf_counter()
    jax.block_until_ready(net(keys, b, args))
    first = time.perf_counter() - t0
    best, med = _best(lambda: net(keys, b, args), calls)
    dets_e, _ = closed_loop.detectors([OBJECT], workers=workers, refine="edges",
                                      weights={OBJECT: weights} if weights else None)  # fmt: skip
    factory_e, args_e = dets_e[OBJECT]
    edg = runner(factory_e)
    jax.block_until_ready(edg(keys, b, args_e))
    edges_best, _ = _best(lambda: edg(keys, b, args_e), calls)
    syn = runner(evaluation.scene_detector)
    jax.block_until_ready(syn(keys, b, None))
    syn_best, _ = _best(lambda: syn(keys, b, None), calls)

    # the parts, same shapes: render the batch at its initial poses, detect on those images
    sc = b.scenario
    o = sc.occluders
    params = [
        scene.SceneParams(
            *(np.asarray(a[i]) for a in (o.centre, o.half, o.C, o.valid)),
            np.asarray(sc.distractor[i]),
            bool(sc.adverse[i]),
            i,
        )  # fmt: skip
        for i in range(n)
    ]
    T = np.asarray(sc.T_co, np.float64)
    frames = np.arange(n)
    rc = factory.image_cfg  # the controller-size renders the loop makes
    imgs = closed_loop.render_batch(OBJECT, rc, T, frames, params, workers)
    t0 = time.perf_counter()
    for f in range(3):
        imgs = closed_loop.render_batch(OBJECT, rc, T, frames + f, params, workers)
    render_s = (time.perf_counter() - t0) / 3
    p, cs = args[:2]
    det = jax.jit(lambda x, k: voting.detect(p, x, k, factory.model_cfg, factory.vote_cfg, cs))
    x = closed_loop.network_view(imgs, closed_loop.SCALE)
    jax.block_until_ready(det(x, keys[0]))
    det_best, _ = _best(lambda: det(x, keys[0]), max(calls, 3))
    closed_loop.close_pools()
    frames_total = n * steps
    return dict(
        batch=n,
        steps=steps,
        workers=workers,
        first_call_s=round(first, 2),
        fps=frames_total / best,
        fps_median=frames_total / med,
        step_ms=1e3 * best / steps,
        render_fps=n / render_s,
        detect_fps=n / det_best,
        synthetic_fps=frames_total / syn_best,
        edges_fps=frames_total / edges_best,
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 64])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--workers", type=int, default=None, help="render processes (default: cores)")
    ap.add_argument("--calls", type=int, default=2)
    ap.add_argument("--json", default=None)
    ap.add_argument("--weights", default=None, help="gear weights file (default: shipped)")
    args = ap.parse_args(argv)
    cores = len(os.sched_getaffinity(0))
    print(f"machine: {machine()}  load {os.getloadavg()[0]:.1f}  device: {jax.devices()[0]}")
    rows = []
    for n in args.batch:
        w = 1 if n == 1 else (args.workers or cores)
        r = bench(n, args.steps, w, args.calls, args.weights)
        rows.append(r)
        print(
            f"batch {n:5d} ({w} render workers): {r['fps']:8.1f} frames/s "
            f"({r['step_ms']:.1f} ms per step; median call {r['fps_median']:.1f} frames/s)  "
            f"render alone {r['render_fps']:.1f}/s, network+voting alone {r['detect_fps']:.1f}/s, "
            f"synthetic-detector episode {r['synthetic_fps']:.3g}/s, with the edge refinement "
            f"{r['edges_fps']:.1f}/s  (first call {r['first_call_s']} s)",
            flush=True,
        )
        if n == 1:
            for key, what in (("fps", "network"), ("edges_fps", "network + edge refinement")):
                ok = "meets" if r[key] >= TARGET_HZ else "misses"
                print(f"  one trial, {what}: {r[key]:.1f} Hz, {ok} the {TARGET_HZ:.0f} Hz target")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": str(jax.devices()[0]), "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
