"""Benchmark of one perception-control step: jaxvs (jit, vmap, scan) against plain NumPy.

One step = ``ekf.predict`` (consistent propagation) + ``ekf.update`` with 9 keypoints
(information form) + ``control.velocity_and_covariance`` (the twist and ``J P J^T``,
``J = dv/d dx`` by ``jax.jacfwd``, or with ``--jacobian analytic`` in closed form, as the NumPy
peer takes it) + ``control.entropy``, built from the public API only. The peer
is ``benchmarks/numpy_reference.py``; both run in this process, on the same inputs, and must
agree (float64, relative 1e-6) before anything is timed.

Printed, per dtype:

(a) single-trial latency of the jitted step (each call timed with ``block_until_ready``, after
    warm-up) against the NumPy step;
(b) throughput of ``jit(vmap(step))`` over 4096 and 65536 trials against a NumPy loop over
    trials (a few hundred trials timed, extrapolated per trial-step);
(c) one jitted call of ``vmap(scan(300 steps))`` over 1024 trials, closed loop: the simulated
    true pose moves with the commanded velocity and the keypoints are its noisy projections;
and, with ``--profile``, each public function of the step jitted alone, vmapped over 65536,
with the kernel counts of the compiled programs.

Run from the repository root: ``python -m benchmarks.bench_step`` (see benchmarks/README.md).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import re
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import numpy_reference as npr  # noqa: E402
from jaxvs import camera, control, ekf, flat, xla_options  # noqa: E402

# The servo configuration (paper Section VI; CONVENTIONS.md).
GAIN = 0.5  # lambda, 1/s
DT = 1.0 / 30.0  # s
SIGMA_V = 0.01  # m/s
SIGMA_W = 0.02  # rad/s
N_KEYPOINTS = 9
POOL = 256  # distinct random trials; batches cycle through them

TARGET_LATENCY_US = 30.0
TARGET_LATENCY_RATIO = 15.0
TARGET_THROUGHPUT = 1e6
TARGET_THROUGHPUT_RATIO = 500.0


# --------------------------------------------------------------------------- problem


def _random_rotation(rng, max_angle):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return npr.so3_exp(axis * rng.uniform(-max_angle, max_angle))


def make_pool(n=POOL, seed=0):
    """``n`` random trials in float64 (dict of stacked NumPy arrays) and the shared set-up.

    Desired pose about 15 cm in front of the object (+-5 cm), true pose about 30 cm away with
    +-10 cm lateral offsets and rotations up to 45 deg, estimate off by one draw of the prior
    (about 1 cm, 2 deg, correlated), pixel covariances of 1-3 px standard deviation with
    correlation, last command a random twist; ``z`` are the noisy projections of the true pose
    after that command.
    """
    rng = np.random.default_rng(seed)
    K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
    X_o = rng.uniform([-0.05, -0.04, -0.02], [0.05, 0.04, 0.02], size=(N_KEYPOINTS, 3))
    sd0 = np.array([0.01, 0.01, 0.01, math.radians(2), math.radians(2), math.radians(2)])
    out = {k: [] for k in ("t", "C", "P", "v_c", "z", "Q", "T_cdo", "t_true", "C_true")}
    for _ in range(n):
        T_cdo = np.eye(4)
        T_cdo[:3, :3] = _random_rotation(rng, math.radians(10))
        T_cdo[:3, 3] = [0.0, 0.0, 0.15] + rng.uniform(-0.05, 0.05, 3)
        C_true = _random_rotation(rng, math.radians(45))
        t_true = np.array([*rng.uniform(-0.1, 0.1, 2), 0.3 + rng.uniform(-0.05, 0.05)])
        Lp = np.diag(sd0) @ (np.eye(6) + np.tril(0.3 * rng.normal(size=(6, 6)), -1))
        P = Lp @ Lp.T
        dx = Lp @ rng.normal(size=6)
        t, C = t_true - dx[:3], npr.so3_exp(-dx[3:]) @ C_true  # truth = retract(estimate, dx)
        v_c = rng.normal(size=6) * [0.05, 0.05, 0.05, 0.1, 0.1, 0.1]
        R = npr.so3_exp(-v_c[3:] * DT)
        t_now, C_now = R @ t_true - v_c[:3] * DT, R @ C_true
        sd = rng.uniform(1.0, 3.0, (N_KEYPOINTS, 2))
        rho = rng.uniform(-0.5, 0.5, N_KEYPOINTS)
        Q = np.empty((N_KEYPOINTS, 2, 2))
        Q[:, 0, 0], Q[:, 1, 1] = sd[:, 0] ** 2, sd[:, 1] ** 2
        Q[:, 0, 1] = Q[:, 1, 0] = rho * sd[:, 0] * sd[:, 1]
        p = X_o @ C_now.T + t_now
        uv = (p[:, :2] / p[:, 2:]) * 600.0 + [320.0, 240.0]
        z = uv + (np.linalg.cholesky(Q) @ rng.normal(size=(N_KEYPOINTS, 2, 1)))[..., 0]
        for k, val in zip(out, (t, C, P, v_c, z, Q, T_cdo, t_now, C_now), strict=True):
            out[k].append(val)
    return {k: np.stack(v) for k, v in out.items()}, X_o, K


def take(pool, n):
    """The first ``n`` trials, cycling through the pool."""
    idx = np.arange(n) % len(pool["t"])
    return {k: v[idx] for k, v in pool.items()}


# XLA options of every timed program: jaxvs's (xla_options.compiler_options(), as its own entry
# points use) unless --xla defaults; set once by main(). "jaxvs" is resolved at the first jit, so
# that importing this module does not start JAX's backend (--cpu-devices must come first).
XLA = {"options": "jaxvs"}


def compiler_options():
    """The benchmark's XLA options (resolving ``"jaxvs"`` on first use)."""
    if XLA["options"] == "jaxvs":
        XLA["options"] = xla_options.compiler_options()
    return XLA["options"]


def jit(f, **kw):
    """``jax.jit`` with the benchmark's XLA options."""
    return jax.jit(f, compiler_options=compiler_options(), **kw)


# --------------------------------------------------------------------------- the steps


# How the step takes the velocity Jacobian ("jacfwd" or "analytic"); set once by main().
STEP = {"jacobian": "jacfwd"}


def jax_step(state, v_c, z, Q, X_o, K, T_cdo):
    """One step from the public API: ``(state, v, Sigma_v, h)``."""
    state = ekf.predict(state, v_c, DT, SIGMA_V, SIGMA_W)
    state, _ = ekf.update(state, z, Q, X_o, K)
    v, Sigma_v = control.velocity_and_covariance(state, T_cdo, GAIN, jacobian=STEP["jacobian"])
    return state, v, Sigma_v, control.entropy(Sigma_v)


STEP_AXES = (0, 0, 0, 0, None, None, 0)  # X_o and K shared by the trials


def carry_step(carry, z, Q, X_o, K, T_cdo):
    """:func:`jax_step` as a recurrence on ``(state, v, Sigma_v, h)`` (for :mod:`jaxvs.flat`):
    the last command is the motion prior of the next step."""
    state, v_c, _, _ = carry
    return jax_step(state, v_c, z, Q, X_o, K, T_cdo)


def numpy_step(t, C, P, v_c, z, Q, X_o, K, T_cdo):
    return npr.step(
        t, C, P, v_c, z, Q, X_o, K, T_cdo, gain=GAIN, dt=DT, sigma_v=SIGMA_V, sigma_w=SIGMA_W
    )


def jax_args(trials, X_o, K, dtype):
    c = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    state = ekf.EKFState(t=c(trials["t"]), C=c(trials["C"]), P=c(trials["P"]))
    return (
        state,
        c(trials["v_c"]),
        c(trials["z"]),
        c(trials["Q"]),
        c(X_o),
        c(K),
        c(trials["T_cdo"]),
    )


def index(args, i):
    """Trial ``i`` of batched step arguments (shared ones unchanged)."""
    return tuple(
        a if ax is None else jax.tree.map(lambda x: x[i], a)
        for a, ax in zip(args, STEP_AXES, strict=True)
    )


def numpy_args(trials, X_o, K, dtype, i):
    g = lambda k: np.asarray(trials[k][i], dtype)  # noqa: E731
    return (
        g("t"),
        g("C"),
        g("P"),
        g("v_c"),
        g("z"),
        g("Q"),
        X_o.astype(dtype),
        K.astype(dtype),
        g("T_cdo"),
    )


def make_episode(n_steps):
    """``vmap``-able closed-loop episode: the world moves with the command, the step follows."""

    def episode(state, v_c, t_true, C_true, noise, Q, X_o, K, T_cdo):
        def body(carry, noise_k):
            state, v_c, t_true, C_true = carry
            t_true, C_true = ekf.motion_model(t_true, C_true, v_c, DT)
            p = (C_true[None] * X_o[:, None, :]).sum(-1) + t_true
            z = camera.project(K, p) + noise_k
            state, v_c, _, h = jax_step(state, v_c, z, Q, X_o, K, T_cdo)
            return (state, v_c, t_true, C_true), h

        (state, v_c, _, _), h = jax.lax.scan(body, (state, v_c, t_true, C_true), noise)
        return state, v_c, h

    return episode


# --------------------------------------------------------------------------- timing


def time_calls(fn, args, calls, rounds, warmup):
    """Per-call seconds (``rounds`` lists of ``calls``), each call blocked until ready."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    out = []
    for _ in range(rounds):
        ts = []
        for _ in range(calls):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            ts.append(time.perf_counter() - t0)
        out.append(ts)
    return out


def summary(rounds):
    """``(median, p10, p90, min round median, max round median)`` over all calls, seconds."""
    flat = np.concatenate(rounds)
    meds = [np.median(r) for r in rounds]
    return np.median(flat), np.percentile(flat, 10), np.percentile(flat, 90), min(meds), max(meds)


def numpy_loop_time(trials, X_o, K, dtype, n, rounds):
    """Seconds per trial-step of a Python loop over ``n`` trials (median of ``rounds``)."""
    args = [numpy_args(trials, X_o, K, dtype, i % len(trials["t"])) for i in range(n)]
    for a in args[:20]:
        numpy_step(*a)
    per = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for a in args:
            numpy_step(*a)
        per.append((time.perf_counter() - t0) / n)
    return per


def verdict(ok):
    return "PASS" if ok else "MISS"


def fmt_rate(x):
    return f"{x:.3g}"


# --------------------------------------------------------------------------- checks


def rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300))


def agreement(trials, X_o, K, dtype, n):
    """Largest relative differences JAX vs NumPy over ``n`` trials, per output."""
    step = jax.jit(jax_step)
    jacobian = jax.jit(
        lambda s, T, g: control.velocity_jacobian(s, T, g, jacobian=STEP["jacobian"])
    )
    args = jax_args(trials, X_o, K, dtype)
    worst = dict.fromkeys(("t", "C", "P", "v", "Sigma_v", "h", "J"), 0.0)
    for i in range(n):
        a = index(args, i)
        state, v, Sv, h = step(*a)
        (t_n, C_n, P_n), v_n, Sv_n, h_n = numpy_step(*numpy_args(trials, X_o, K, np.float64, i))
        J = jacobian(state, a[6], GAIN)
        J_n = npr.velocity_jacobian(t_n, C_n, trials["T_cdo"][i], GAIN)
        for k, (x, y) in {
            "t": (state.t, t_n),
            "C": (state.C, C_n),
            "P": (state.P, P_n),
            "v": (v, v_n),
            "Sigma_v": (Sv, Sv_n),
            "h": (h, h_n),
            "J": (J, J_n),
        }.items():
            worst[k] = max(worst[k], rel(x, y))
    return worst


def check_vmap(trials, X_o, K, dtype):
    """The vmapped step gives the single-trial answers (relative)."""
    args = jax_args(take(trials, 8), X_o, K, dtype)
    out_b = jax.jit(jax.vmap(jax_step, in_axes=STEP_AXES))(*args)
    step = jax.jit(jax_step)
    worst = 0.0
    for i in range(8):
        out_1 = step(*index(args, i))
        for x, y in zip(
            jax.tree.leaves(jax.tree.map(lambda x, i=i: x[i], out_b)),
            jax.tree.leaves(out_1),
            strict=True,
        ):
            worst = max(worst, rel(x, y))
    return worst


# --------------------------------------------------------------------------- report


def _main_module() -> str:
    """The benchmark actually run (``benchmarks.bench_episode`` imports this module's helpers)."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    return spec.name if spec is not None else "benchmarks.bench_step"


def machine():
    model = "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        nproc = len(os.sched_getaffinity(0))
    except AttributeError:
        nproc = os.cpu_count()
    return {
        "nproc": nproc,
        "cpu": model,
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jax.lib.__version__ if hasattr(jax.lib, "__version__") else "?",
        "numpy": np.__version__,
        "devices": ", ".join(str(d) for d in jax.devices()),
        "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE", "(unset)"),
        "XLA_FLAGS": os.environ.get("XLA_FLAGS", "(unset)"),
        "dispatch": "async (JAX's default)"
        if jax.config.values["jax_cpu_enable_async_dispatch"]
        else "sync (xla_options.sync_dispatch)",
        "load average (1, 5, 15 min)": ", ".join(f"{x:.2f}" for x in os.getloadavg()),
        "command": " ".join(
            [os.path.basename(sys.executable), "-m", _main_module(), *sys.argv[1:]]
        ),
    }


def kernel_counts(fn, args):
    """Kernels in the compiled program: fusions, dots, custom calls, other ops (entry
    computation), and reductions anywhere in it (each costs a one-problem call more than an
    elementwise kernel: ``jaxvs._backend.by_batching``)."""
    text = fn.lower(*args).compile().as_text()
    entry = text[text.index("\nENTRY") :]
    ops = re.findall(r"=\s*\S+\s+([a-z][\w-]*)\(", entry)
    skip = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast"}
    counts = {k: ops.count(k) for k in ("fusion", "dot", "custom-call")}
    counts["other"] = sum(1 for o in ops if o not in skip and o not in counts)
    counts["reduce"] = len(re.findall(r"\sreduce\(", text))
    return counts


def fmt_counts(c):
    return (
        f"{c['fusion']} fusions, {c['reduce']} reductions, {c['dot']} dots, "
        f"{c['custom-call']} custom calls, {c['other']} other"
    )


def add_xla_arguments(p) -> None:
    """``--xla`` and ``--cpu-devices``, shared by the benchmarks that time jitted programs."""
    p.add_argument(
        "--xla",
        choices=("jaxvs", "defaults"),
        default="jaxvs",
        help="compiler options: jaxvs.xla_options (default) or XLA's defaults",
    )
    p.add_argument(
        "--cpu-devices",
        type=int,
        default=1,
        help="split the batched trials over this many XLA CPU devices (jax_num_cpu_devices): "
        "one program partition per core, no hand-offs between cores",
    )
    p.add_argument(
        "--dispatch",
        choices=("async", "sync"),
        default="async",
        help="JAX's CPU dispatch: asynchronous (JAX's default) or inline on the calling thread "
        "(jaxvs.xla_options.sync_dispatch, for one-call-at-a-time loops)",
    )


def apply_xla_arguments(opts) -> None:
    """Set the device count and the dispatch (before anything starts the backend) and the
    compiler options."""
    xla_options.sync_dispatch(opts.dispatch == "sync")
    if opts.cpu_devices > 1:
        jax.config.update("jax_num_cpu_devices", opts.cpu_devices)
    XLA["options"] = xla_options.compiler_options() if opts.xla == "jaxvs" else None


def shard(args, axes):
    """Batched arguments split along their trial axis over all CPU devices (``--cpu-devices``),
    shared ones replicated; unchanged with one device. ``jit`` then runs one partition per device."""
    devices = jax.devices()
    if len(devices) == 1:
        return args
    mesh = jax.sharding.Mesh(np.array(devices), ("trials",))

    def put(a, ax):
        spec = () if ax is None else (None,) * ax + ("trials",)
        return jax.device_put(
            a, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(*spec))
        )

    return tuple(put(a, ax) for a, ax in zip(args, axes, strict=True))


def chunked_step(chunk: int):
    """The batched step as ``lax.map(step, trials, batch_size=chunk)``: ``vmap`` over chunks of
    ``chunk`` trials, one chunk after another (a chunk's intermediates fit the cache, presumably); with
    several CPU devices, each maps over its own trials (``shard_map``)."""

    def local(*args):
        shared = [a for a, ax in zip(args, STEP_AXES, strict=True) if ax is None]
        batched = tuple(a for a, ax in zip(args, STEP_AXES, strict=True) if ax == 0)

        def one(trial):
            it, sh = iter(trial), iter(shared)
            return jax_step(*[next(it) if ax == 0 else next(sh) for ax in STEP_AXES])

        return jax.lax.map(one, batched, batch_size=chunk)

    devices = jax.devices()
    if len(devices) == 1:
        return jit(local)
    P = jax.sharding.PartitionSpec
    mesh = jax.sharding.Mesh(np.array(devices), ("trials",))
    specs = tuple(P() if ax is None else P("trials") for ax in STEP_AXES)
    return jit(jax.shard_map(local, mesh=mesh, in_specs=specs, out_specs=P("trials")))


def throughput_row(label, fn, args, n_trials, np_rate, calls) -> None:
    """Time ``fn(*args)`` over ``n_trials`` trials; print trial-steps/s against the NumPy loop."""
    s = summary(time_calls(fn, args, calls, 1, warmup=2))
    rate = n_trials / s[0]
    ratio = rate / np_rate
    print(
        f"{label}: {s[0] * 1e3:8.2f} ms per call [{s[1] * 1e3:.2f}, {s[2] * 1e3:.2f}] "
        f"= {fmt_rate(rate)} trial-steps/s [{fmt_rate(n_trials / s[2])}, "
        f"{fmt_rate(n_trials / s[1])}]   {verdict(rate >= TARGET_THROUGHPUT)} (>= 1e6)   "
        f"{ratio:6.1f}x NumPy {verdict(ratio >= TARGET_THROUGHPUT_RATIO)} "
        f"(>= {TARGET_THROUGHPUT_RATIO:g}x)"
    )


def shard_note() -> str:
    n = len(jax.devices())
    return "" if n == 1 else f" (split over {n} CPU devices)"


def run_dtype(name, pool, X_o, K, opts):
    dtype = {"float32": jnp.float32, "float64": jnp.float64}[name]
    ndt = np.dtype(name)
    q = opts.quick
    print(f"\n=== {name} ===")

    if name == "float64":
        worst = agreement(pool, X_o, K, jnp.float64, 32)
        print("agreement JAX vs NumPy, float64, 32 trials, max relative difference:")
        print("  " + ", ".join(f"{k} {v:.1e}" for k, v in worst.items()))
        bad = {k: v for k, v in worst.items() if not v <= 1e-6}
        assert not bad, f"JAX and NumPy disagree beyond 1e-6 relative: {bad}"
    else:
        worst = agreement(pool, X_o, K, dtype, 32)
        print(f"{name} JAX vs float64 NumPy, 32 trials, max relative difference (information):")
        print("  " + ", ".join(f"{k} {v:.1e}" for k, v in worst.items()))
    print(
        f"vmapped vs single-trial JAX, max relative difference: {check_vmap(pool, X_o, K, dtype):.1e}"
    )

    # (a) single-trial latency.
    args = index(jax_args(take(pool, 1), X_o, K, dtype), 0)
    step = jit(jax_step)
    floor = jit(lambda s, v, z, Q, X, K, T: (s, v, v, v[0]))  # same arguments, no work
    calls, rounds = (200, 3) if q else (1000, 5)
    j = summary(time_calls(step, args, calls, rounds, warmup=200))
    f0 = summary(time_calls(floor, args, calls, rounds, warmup=200))
    n_args = numpy_args(pool, X_o, K, ndt, 0)
    n = summary(time_calls(lambda *a: numpy_step(*a), n_args, calls // 5, rounds, warmup=20))
    ratio_a = n[0] / j[0]
    # The same step with one buffer in and out (jaxvs.flat): the carry (state, v, Sigma_v, h).
    carry0 = (args[0], args[1], jnp.zeros((6, 6), dtype), jnp.zeros((), dtype))
    fstep, layout = flat.flat_recurrence(carry_step, carry0, compiler_options=compiler_options())
    x0 = jnp.asarray(layout.pack_numpy(carry0))
    fargs = (x0, *args[2:])
    fl = summary(time_calls(fstep, fargs, calls, rounds, warmup=200))
    read_v = lambda *a: layout.view(fstep(*a), leaf=3)  # noqa: E731 (the velocity, on the host)
    fr = summary(time_calls(read_v, fargs, calls, rounds, warmup=200))
    same = all(
        np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(
            jax.tree.leaves(layout.view(fstep(*fargs))),
            jax.tree.leaves(step(*args)),
            strict=True,
        )
    )
    ratio_f = n[0] / fl[0]
    print(f"kernels in the compiled step: {fmt_counts(kernel_counts(step, args))}")
    print("(a) single trial, per call: median [p10, p90] (range of the medians of the rounds)")
    print(
        f"    JAX jit      {j[0] * 1e6:7.1f} us [{j[1] * 1e6:.1f}, {j[2] * 1e6:.1f}] "
        f"({j[3] * 1e6:.1f}-{j[4] * 1e6:.1f}), {rounds}x{calls} calls   "
        f"{verdict(j[0] * 1e6 <= TARGET_LATENCY_US)} (<= {TARGET_LATENCY_US:g} us)"
    )
    print(
        f"    NumPy        {n[0] * 1e6:7.1f} us [{n[1] * 1e6:.1f}, {n[2] * 1e6:.1f}] "
        f"({n[3] * 1e6:.1f}-{n[4] * 1e6:.1f}), {rounds}x{calls // 5} calls"
    )
    print(
        f"    ratio NumPy/JAX {ratio_a:5.1f}x   {verdict(ratio_a >= TARGET_LATENCY_RATIO)} "
        f"(>= {TARGET_LATENCY_RATIO:g}x)"
    )
    print(
        f"    jit dispatch floor (same arguments, no work): {f0[0] * 1e6:.1f} us "
        f"[{f0[1] * 1e6:.1f}, {f0[2] * 1e6:.1f}]"
    )
    print(
        f"    jaxvs.flat   {fl[0] * 1e6:7.1f} us [{fl[1] * 1e6:.1f}, {fl[2] * 1e6:.1f}] "
        f"({fl[3] * 1e6:.1f}-{fl[4] * 1e6:.1f}), one buffer in and out (M={layout.size}), "
        f"{'bit-identical to' if same else 'DIFFERS from'} the pytree step   "
        f"{verdict(fl[0] * 1e6 <= TARGET_LATENCY_US)} (<= {TARGET_LATENCY_US:g} us)"
    )
    print(
        f"    ratio NumPy/jaxvs.flat {ratio_f:5.1f}x   {verdict(ratio_f >= TARGET_LATENCY_RATIO)} "
        f"(>= {TARGET_LATENCY_RATIO:g}x); with the velocity read on the host (layout.view(x, leaf=3)): "
        f"{fr[0] * 1e6:.1f} us [{fr[1] * 1e6:.1f}, {fr[2] * 1e6:.1f}]"
    )

    # (b) throughput, vmapped, against a NumPy loop.
    n_loop = 100 if q else opts.numpy_trials
    per = numpy_loop_time(pool, X_o, K, ndt, n_loop, 3 if q else 5)
    np_rate = 1.0 / np.median(per)
    print(
        f"(b) NumPy loop: {n_loop} trials timed, {len(per)} rounds, extrapolated: "
        f"{np.median(per) * 1e6:.1f} us per trial-step ({min(per) * 1e6:.1f}-{max(per) * 1e6:.1f}) "
        f"= {fmt_rate(np_rate)} trial-steps/s"
    )
    vstep = jit(jax.vmap(jax_step, in_axes=STEP_AXES))
    where = shard_note()
    if where:
        one_device = jax_args(take(pool, 512), X_o, K, dtype)
        a, b = vstep(*one_device), vstep(*shard(one_device, STEP_AXES))
        d = max(rel(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))
        print(f"    split over the devices vs one device, max relative difference: {d:.1e}")
    for B in opts.batches:
        bargs = shard(jax_args(take(pool, B), X_o, K, dtype), STEP_AXES)

        throughput_row(f"    vmap {B:6d}{where}", vstep, bargs, B, np_rate, 3 if q else 10)
        per_device = B // len(jax.devices())
        if opts.chunk and per_device > opts.chunk and per_device % opts.chunk == 0:
            cstep = chunked_step(opts.chunk)
            d = max(  # elementwise, so that one bad trial among 65536 shows
                float(np.max(np.abs(np.asarray(x, float) - np.asarray(y, float))))
                / max(float(np.max(np.abs(np.asarray(y, float)))), 1e-300)
                for x, y in zip(
                    jax.tree.leaves(cstep(*bargs)), jax.tree.leaves(vstep(*bargs)), strict=True
                )
            )
            assert d <= 1e-4, f"lax.map and vmap disagree: {d:.1e} relative (max entry)"
            label = f"      lax.map(batch_size={opts.chunk}){where} (vs vmap: {d:.1e} max entry)"
            throughput_row(label, cstep, bargs, B, np_rate, 3 if q else 10)

    # (c) one jitted call: vmap over trials of a scan over steps, closed loop.
    B, T = opts.scan_trials, opts.scan_steps
    tr = take(pool, B)
    rng = np.random.default_rng(1)
    L = np.linalg.cholesky(tr["Q"])  # (B, N, 2, 2)
    noise = (L[None] @ rng.normal(size=(T, B, N_KEYPOINTS, 2, 1)))[..., 0]
    state, v_c, _, Q, Xj, Kj, T_cdo = jax_args(tr, X_o, K, dtype)
    c = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    sargs = (state, v_c, c(tr["t_true"]), c(tr["C_true"]), c(noise), Q, Xj, Kj, T_cdo)
    axes = (0, 0, 0, 0, 1, 0, None, None, 0)
    sargs = shard(sargs, axes)
    episode = jit(jax.vmap(make_episode(T), in_axes=axes))
    t0 = time.perf_counter()
    out = jax.block_until_ready(episode(*sargs))
    compile_s = time.perf_counter() - t0
    assert np.all(np.isfinite(np.asarray(out[2]))), "non-finite entropy in the episode"
    s = summary(time_calls(episode, sargs, 2 if q else 5, 1, warmup=1))
    print(
        f"(c) jit(vmap(scan {T} steps)) over {B} trials{where}, closed loop: {s[0] * 1e3:.1f} ms per call "
        f"[{s[1] * 1e3:.1f}, {s[2] * 1e3:.1f}] = {fmt_rate(B * T / s[0])} trial-steps/s "
        f"[{fmt_rate(B * T / s[2])}, {fmt_rate(B * T / s[1])}] (first call, with compilation: {compile_s:.1f} s)"
    )
    return {"single": j, "numpy": n, "rate_np": np_rate}


def profile(pool, X_o, K, dtype, B):
    """Each public function of the step jitted alone: vmapped over ``B`` trials, and one trial."""
    print(f"\n=== profile: each part jitted alone, {jnp.dtype(dtype).name} ===")
    state, v_c, z, Q, Xj, Kj, T_cdo = jax_args(take(pool, B), X_o, K, dtype)
    parts = [
        ("predict", lambda s, v: ekf.predict(s, v, DT, SIGMA_V, SIGMA_W), (0, 0)),
        ("update", lambda s, z, Q, X, K: ekf.update(s, z, Q, X, K)[0], (0, 0, 0, None, None)),
        (
            "pbvs_velocity_from_state",
            lambda s, T: control.pbvs_velocity_from_state(s, T, GAIN),
            (0, 0),
        ),
        (
            "velocity_covariance",
            lambda s, T: control.velocity_covariance(s, T, GAIN, jacobian=STEP["jacobian"]),
            (0, 0),
        ),
        ("entropy", control.entropy, (0,)),
    ]
    # Inputs of each part: the outputs of the parts before it.
    s_pred = jit(jax.vmap(parts[0][1]))(state, v_c)
    s_post = jit(jax.vmap(parts[1][1], in_axes=parts[1][2]))(s_pred, z, Q, Xj, Kj)
    Sv = jit(jax.vmap(parts[3][1]))(s_post, T_cdo)
    inputs = [(state, v_c), (s_pred, z, Q, Xj, Kj), (s_post, T_cdo), (s_post, T_cdo), (Sv,)]
    rows = []
    for (name, fn, axes), args in zip(parts, inputs, strict=True):
        vfn = jit(jax.vmap(fn, in_axes=axes))
        per = summary(time_calls(vfn, args, 7, 1, warmup=2))[0] / B
        one = tuple(
            a if ax is None else jax.tree.map(lambda x: x[0], a)
            for a, ax in zip(args, axes, strict=True)
        )
        single = summary(time_calls(jit(fn), one, 500, 3, warmup=100))[0]
        rows.append((name, per, single, kernel_counts(jit(fn), one)))
    vstep = jit(jax.vmap(jax_step, in_axes=STEP_AXES))
    full = summary(time_calls(vstep, (state, v_c, z, Q, Xj, Kj, T_cdo), 7, 1, warmup=2))[0] / B
    total = sum(r[1] for r in rows)
    print(
        f"{'part':26s} {'vmap ' + str(B) + ', ns/trial':>22s} {'share':>6s} {'1 trial, us':>12s}  kernels (1-trial program)"
    )
    for name, per, single, counts in rows:
        print(
            f"{name:26s} {per * 1e9:22.0f} {per / total:6.0%} {single * 1e6:12.1f}  {fmt_counts(counts)}"
        )
    print(f"{'sum of the parts':26s} {total * 1e9:22.0f}")
    print(f"{'whole step, one program':26s} {full * 1e9:22.0f}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--dtypes", nargs="+", default=["float32", "float64"], choices=["float32", "float64"]
    )
    p.add_argument("--batches", nargs="+", type=int, default=[4096, 65536])
    p.add_argument(
        "--chunk",
        type=int,
        default=4096,
        help="also time batches of more than this many trials per device as "
        "lax.map(step, batch_size=CHUNK) (0: don't)",
    )
    p.add_argument("--numpy-trials", type=int, default=300, help="trials of the timed NumPy loop")
    p.add_argument("--scan-steps", type=int, default=300)
    p.add_argument("--scan-trials", type=int, default=1024)
    p.add_argument(
        "--profile", action="store_true", help="time each part alone (float32, vmap 65536)"
    )
    p.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke test)")
    p.add_argument(
        "--jacobian",
        choices=control.VELOCITY_JACOBIANS,
        default="jacfwd",
        help="how the step takes Sigma_v's Jacobian (the NumPy peer's is analytic)",
    )
    add_xla_arguments(p)
    opts = p.parse_args(argv)
    apply_xla_arguments(opts)
    STEP["jacobian"] = opts.jacobian

    info = machine()
    info["XLA compiler options"] = XLA["options"] or "XLA defaults"
    info["velocity Jacobian"] = opts.jacobian
    print("One perception-control step: jaxvs vs NumPy")
    for k, v in info.items():
        print(f"  {k}: {v}")
    print(
        "  NumPy runs with the environment as is (OPENBLAS_CORETYPE above); XLA uses its default "
        "CPU thread pool."
    )
    pool, X_o, K = make_pool()
    for name in opts.dtypes:
        run_dtype(name, pool, X_o, K, opts)
    if opts.profile:
        profile(pool, X_o, K, jnp.float32, max(opts.batches))


if __name__ == "__main__":
    main()
