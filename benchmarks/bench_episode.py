"""Benchmark of closed-loop episodes: ``servo.run`` per method against a NumPy loop.

For each method (``ibvs``, ``pbvs``, ``ekf``): one jitted ``servo.run`` of ``--trials`` episodes
of ``--steps`` frames on the free camera world with the synthetic detector (1 px noise), float32,
timed after compilation (compile time reported separately), in episodes per second. Beside it, a
NumPy loop of the same EKF episode (``numpy_reference.step`` + exact SE(3) integration of the
command + noisy projections) timed on a few episodes and extrapolated. ``--profile`` times the
parts of the EKF episode alone, each as a jitted ``vmap(scan)`` of the same shape: detector,
world, controller step; the rest of ``servo.run`` (stop logic, recording) is the difference.

Run from the repository root: ``python -m benchmarks.bench_episode`` (see benchmarks/README.md).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import numpy_reference as npr
from benchmarks.bench_step import (
    XLA,
    add_xla_arguments,
    apply_xla_arguments,
    jit,
    machine,
    shard,
    shard_note,
    summary,
)
from jaxvs import detector, objects, servo, trials, worlds

TARGET_EKF = 1000.0  # episodes/s
GAIN = 1.0
OBJECT = "gear"


def setup(n_trials, dtype=jnp.float32):
    names = objects.names()
    obj = objects.get(OBJECT if OBJECT in names else names[0])
    X_o = jnp.asarray(obj.keypoints, dtype)
    K = jnp.asarray([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]], dtype)
    tr = trials.sample_batch(jax.random.PRNGKey(0), n_trials, X_o, K)
    noise = detector.SyntheticNoise(sigma_px=1.0)
    return X_o, K, tr, noise


def make_run(method, X_o, K, noise, cfg):
    world = worlds.free_camera(max_linear=0.3, max_angular=1.0)
    ctrl = servo.make_controller(method, X_o, K, cfg.dt, gain=GAIN)

    def detect(k, T):
        return detector.synthetic(k, T, X_o, K, noise)

    return jit(lambda key, tr: servo.run(key, tr, world, detect, ctrl, cfg)), world, ctrl


def time_jax(fn, args, calls):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    ts = []
    for _ in range(calls):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return out, compile_s, ts


# --------------------------------------------------------------------------- NumPy peer


def numpy_episode(T_co, T_cdo, T_init, P0, X_o, K, steps, dt, rng, sigma_px=1.0):
    """The EKF episode in NumPy: measure, EKF-PBVS step, integrate the twist (free camera)."""
    t, C, P = T_init[:3, 3].copy(), T_init[:3, :3].copy(), P0.copy()
    Q = np.broadcast_to(np.eye(2) * sigma_px**2, (len(X_o), 2, 2))
    v = np.zeros(6)
    for _ in range(steps):
        p = X_o @ T_co[:3, :3].T + T_co[:3, 3]
        uv = p[:, :2] / p[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        z = uv + sigma_px * rng.normal(size=uv.shape)
        (t, C, P), v, _, _ = npr.step(
            t, C, P, v, z, Q, X_o, K, T_cdo, gain=GAIN, dt=dt, sigma_v=0.01, sigma_w=0.02
        )
        v = np.concatenate([np.clip(v[:3], -0.3, 0.3), np.clip(v[3:], -1.0, 1.0)])
        xi = -v * dt
        T = np.eye(4)
        T[:3, :3] = npr.so3_exp(xi[3:])
        T[:3, 3] = npr.so3_left_jacobian(xi[3:]) @ xi[:3]
        T_co = T @ T_co
    return T_co


# --------------------------------------------------------------------------- profile


def profile(X_o, K, tr, noise, cfg, calls):
    """The EKF episode's parts alone, each ``jit(vmap(scan))`` over the same trials and steps."""
    B, T = tr.T_co.shape[0], cfg.steps
    run, world, ctrl = make_run("ekf", X_o, K, noise, cfg)
    keys = jax.random.split(jax.random.PRNGKey(1), B)
    meas0 = jax.vmap(lambda k, T: detector.synthetic(k, T, X_o, K, noise))(keys, tr.T_co)
    cs0 = jit(jax.vmap(ctrl.init))(tr.T_cdo, meas0)
    w0 = jax.vmap(world.reset)(tr)
    v0 = jnp.full((B, 6), 0.01, X_o.dtype)

    def scan_of(body):
        return lambda c, k: jax.lax.scan(body, c, jax.random.split(k, T))[1]

    det = scan_of(lambda T_co, k: (T_co, detector.synthetic(k, T_co, X_o, K, noise).z))
    wld = scan_of(lambda w, k: (world.step(w, v0[0], cfg.dt), w.T_co))
    meas_fixed = jax.tree.map(lambda x: x[0], meas0)

    def ctrl_body(cs, k):
        cs, v, ex = ctrl.step(cs, meas_fixed)
        return cs, (v, ex.entropy)

    ctl = scan_of(ctrl_body)
    parts = {
        "detector (synthetic)": (jit(jax.vmap(det)), (tr.T_co, keys)),
        "world (free camera)": (jit(jax.vmap(wld)), (w0, keys)),
        "controller step (ekf)": (jit(jax.vmap(ctl)), (cs0, keys)),
        "servo.run (whole episode)": (run, (jax.random.PRNGKey(2), tr)),
    }
    res = {}
    for name, (fn, args) in parts.items():
        _, _, ts = time_jax(fn, args, calls)
        res[name] = np.median(ts)
    print(f"\n=== profile: ekf episode parts, {B} trials x {T} steps, float32 ===")
    whole = res["servo.run (whole episode)"]
    for name, s in res.items():
        print(f"  {name:28s} {s * 1e3:9.1f} ms  {s / whole:6.0%}  {B * T / s:9.3g} trial-steps/s")
    rest = whole - sum(v for k, v in res.items() if not k.startswith("servo"))
    print(f"  {'rest (init, stop, recording)':28s} {rest * 1e3:9.1f} ms  {rest / whole:6.0%}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--methods", nargs="+", default=list(servo.METHODS), choices=servo.METHODS)
    p.add_argument("--trials", type=int, default=1024)
    p.add_argument(
        "--pnp-trials",
        type=int,
        default=None,
        help="trials for ibvs/pbvs (per-frame PnP is slow on the CPU; default: --trials)",
    )
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--calls", type=int, default=3, help="timed calls per method after compile")
    p.add_argument("--numpy-episodes", type=int, default=3)
    p.add_argument("--profile", action="store_true")
    add_xla_arguments(p)
    opts = p.parse_args(argv)
    apply_xla_arguments(opts)

    info = machine()
    info["command"] = info["command"].replace("bench_step", "bench_episode")
    info["XLA compiler options"] = XLA["options"] or "XLA defaults"
    print("Closed-loop episodes: jaxvs servo.run vs a NumPy loop")
    for k, v in info.items():
        print(f"  {k}: {v}")
    cfg = servo.EpisodeConfig(steps=opts.steps)

    rates = {}
    for method in opts.methods:
        n = opts.trials if method == "ekf" else (opts.pnp_trials or opts.trials)
        X_o, K, tr, noise = setup(n)
        (tr,) = shard((tr,), (0,))
        run, _, _ = make_run(method, X_o, K, noise, cfg)
        ep, compile_s, ts = time_jax(run, (jax.random.PRNGKey(3), tr), opts.calls)
        s = summary([ts])
        rates[method] = n / s[0]
        conv = float(np.mean(np.asarray(ep.converged)))
        print(
            f"  {method:4s} {n:5d} x {opts.steps} steps{shard_note()}: {s[0]:8.3f} s per call "
            f"[{min(ts):.3f}, {max(ts):.3f}] = {rates[method]:9.1f} episodes/s "
            f"({n * opts.steps / s[0]:.3g} trial-steps/s); compile {compile_s:.1f} s; "
            f"converged {conv:.0%}"
        )

    # NumPy peer of the EKF episode (the same trials, the filter started at the JAX init).
    X_o, K, tr, noise = setup(max(opts.numpy_episodes, 1))
    _, _, ctrl = make_run("ekf", X_o, K, noise, cfg)
    meas0 = jax.vmap(lambda k, T: detector.synthetic(k, T, X_o, K, noise))(
        jax.random.split(jax.random.PRNGKey(4), opts.numpy_episodes), tr.T_co
    )
    cs0 = jit(jax.vmap(ctrl.init))(tr.T_cdo, meas0)
    f64 = lambda x: np.asarray(x, np.float64)  # noqa: E731
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for i in range(opts.numpy_episodes):
        T_init = np.eye(4)
        T_init[:3, :3], T_init[:3, 3] = f64(cs0.filter.C[i]), f64(cs0.filter.t[i])
        numpy_episode(
            f64(tr.T_co[i]),
            f64(tr.T_cdo[i]),
            T_init,
            f64(cs0.filter.P[i]),
            f64(X_o),
            f64(K),
            opts.steps,
            cfg.dt,
            rng,
        )
    np_s = (time.perf_counter() - t0) / opts.numpy_episodes
    print(
        f"  NumPy loop, ekf episode: {np_s * 1e3:.1f} ms per episode "
        f"({opts.numpy_episodes} timed, extrapolated) = {1 / np_s:.2f} episodes/s"
    )
    for method, r in rates.items():
        print(f"  ratio {method} / NumPy ekf loop: {r * np_s:.0f}x")
    if "ekf" in rates:
        ok = "PASS" if rates["ekf"] >= TARGET_EKF else "MISS"
        print(f"  ekf: {rates['ekf']:.0f} episodes/s   {ok} (>= {TARGET_EKF:g})")
    if opts.profile:
        X_o, K, tr, noise = setup(opts.trials)
        profile(X_o, K, tr, noise, cfg, opts.calls)


if __name__ == "__main__":
    main()
