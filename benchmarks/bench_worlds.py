"""Benchmark of the worlds: the free camera against the Panda arm (pure-JAX kinematic arm and
``mjx.step``), and C MuJoCo's ``mj_step`` on the same MjModel.

Printed (float32, 30 Hz control, ``--substeps`` physics steps per control step, default 2):

(a) world steps alone: ``jit(scan over T control steps of a batched world.step)`` with one
    random small twist per world, batched by ``vmap`` and by ``lax.map`` (chunks of
    ``--chunk`` worlds, vmapped inside), in world-steps/s, with the compile time;
(b) C MuJoCo: ``mj_step`` in a Python loop (one world, ``substeps`` calls per world step, the
    control set each call) and ``mujoco.rollout`` (open-loop, C threads) over a batch;
(c) closed loop: ``jaxvs.servo.run`` (EKF-PBVS controller, synthetic detector, the world) over a
    batch of sampled trials, in trial-steps/s, with the compile time;
(d) with ``--cache-check``: the same closed-loop program compiled in two fresh processes that
    share a new persistent compilation cache (time to first result, cold and warm).

Run from the repository root, e.g.::

    python -m benchmarks.bench_worlds                           # CPU, defaults
    python -m benchmarks.bench_worlds --no-fusion-emitters      # CPU, XLA's fusion emitters off
    python -m benchmarks.bench_worlds --gpu                     # on a GPU: large batches

``--no-fusion-emitters`` sets ``XLA_FLAGS=--xla_cpu_use_fusion_emitters=false`` before JAX starts
(it must come before the first computation); :data:`jaxvs.xla_options.CPU_OPTIONS` says why
jaxvs's own programs compile without them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

FLAG = "--xla_cpu_use_fusion_emitters=false"


def _parse():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--gpu", action="store_true", help="large batches (run on a GPU)")
    p.add_argument("--no-fusion-emitters", action="store_true", help=f"XLA_FLAGS={FLAG}")
    p.add_argument("--substeps", type=int, default=2)
    p.add_argument("--steps", type=int, default=30, help="control steps per timed call")
    p.add_argument("--chunk", type=int, default=64, help="lax.map chunk (worlds per vmap)")
    p.add_argument("--worlds", default="free,kinematic,mjx")
    p.add_argument("--batches", default=None, help="comma list (default: by platform)")
    p.add_argument("--mjx-batches", default=None, help="comma list for mjx (default: by platform)")
    p.add_argument(
        "--loop-batches", default=None, help="closed-loop batches (default: by platform)"
    )
    p.add_argument("--loop-steps", type=int, default=60)
    p.add_argument("--skip", default="", help="comma list of sections to skip: a,b,c")
    p.add_argument("--cache-check", action="store_true", help="section (d)")
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--_cache_child", default=None, help=argparse.SUPPRESS)
    return p.parse_args()


ARGS = _parse()
if ARGS.no_fusion_emitters:
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + FLAG).strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jaxvs.demo_part import demo_keypoints  # noqa: E402

from jaxvs import camera, detector, panda, servo, trials, worlds  # noqa: E402

DT = 1.0 / 30.0
K = camera.intrinsics(615.0, 615.0, 320.0, 240.0)
X_O = demo_keypoints().astype(np.float32)  # the demo part (jaxvs.demo_part), 9 keypoints


def _ints(s, default):
    return [int(x) for x in s.split(",")] if s else default


def _make_world(name, substeps):
    if name == "free":
        return worlds.free_camera()
    return panda.panda_world(DT, substeps=substeps, backend=name)


def _trials(n, seed=0):
    sample = jax.jit(lambda k: trials.sample_batch(k, n, jnp.asarray(X_O), K))
    return sample(jax.random.PRNGKey(seed))


def _timed(f, *args, repeats=3):
    """(compile + first call) seconds and the best of ``repeats`` timed calls, seconds."""
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return first, best


def _batched(fn, how, chunk):
    """``vmap`` over the batch, or ``lax.map`` over chunks of ``chunk`` worlds vmapped inside.

    The chunking is explicit (``lax.map(..., batch_size=)`` infers a reshape that fails on the
    zero-size leaves of ``mjx.Data``, e.g. an empty contact buffer); the batch must divide.
    """
    if how == "vmap":
        return jax.vmap(fn)
    inner = jax.vmap(fn)

    def chunked(*xs):
        B = jax.tree.leaves(xs)[0].shape[0]
        if B % chunk:
            raise ValueError(f"batch {B} is not a multiple of --chunk {chunk}")
        split = jax.tree.map(lambda x: x.reshape((B // chunk, chunk) + x.shape[1:]), xs)
        out = jax.lax.map(lambda a: inner(*a), split)
        return jax.tree.map(lambda x: x.reshape((B,) + x.shape[2:]), out)

    return chunked


# --------------------------------------------------------------------------- (a) world steps


def bench_world_steps(name, B, how, steps, substeps, chunk):
    world = _make_world(name, substeps)
    tr = _trials(B)
    v = jax.random.uniform(jax.random.PRNGKey(1), (B, 6), jnp.float32, -1.0, 1.0)
    v = v * jnp.array([0.05, 0.05, 0.05, 0.2, 0.2, 0.2], jnp.float32)
    states = jax.block_until_ready(jax.jit(jax.vmap(world.reset))(tr))

    def roll(s, vi):
        def body(s, _):
            return world.step(s, vi, DT), None

        return jax.lax.scan(body, s, None, length=steps)[0]

    f = jax.jit(_batched(roll, how, min(chunk, B)))
    first, best = _timed(f, states, v)
    return dict(
        section="a",
        world=name,
        batch=B,
        how=how,
        steps=steps,
        substeps=substeps,
        compile_s=first - best,
        call_s=best,
        world_steps_per_s=B * steps / best,
        us_per_world_step=best / (B * steps) * 1e6,
    )


# --------------------------------------------------------------------------- (b) C MuJoCo


def bench_c_mujoco(substeps, B, steps):
    import mujoco

    m = panda.panda_model(dt_control=DT, substeps=substeps)
    d = mujoco.MjData(m)
    d.qpos[:7] = panda.nominal_configuration()
    mujoco.mj_forward(m, d)
    ctrl = np.full(7, 0.1)
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        for _ in range(substeps):
            d.ctrl[:] = ctrl
            mujoco.mj_step(m, d)
    loop = (time.perf_counter() - t0) / n
    out = [
        dict(
            section="b",
            world="C mj_step (Python loop)",
            batch=1,
            substeps=substeps,
            us_per_world_step=loop * 1e6,
            world_steps_per_s=1.0 / loop,
        )
    ]
    try:
        from mujoco import rollout

        nstate = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        state0 = np.zeros(nstate)
        mujoco.mj_getState(m, d, state0, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        init = np.tile(state0, (B, 1))
        control = np.full((B, steps * substeps, m.nu), 0.1)
        datas = [mujoco.MjData(m) for _ in range(os.cpu_count() or 1)]
        rollout.rollout(m, datas, init, control)  # warm-up
        t0 = time.perf_counter()
        rollout.rollout(m, datas, init, control)
        el = time.perf_counter() - t0
        out.append(
            dict(
                section="b",
                world=f"C mujoco.rollout ({len(datas)} threads)",
                batch=B,
                substeps=substeps,
                us_per_world_step=el / (B * steps) * 1e6,
                world_steps_per_s=B * steps / el,
            )
        )
    except Exception as e:  # noqa: BLE001 - report and go on
        print(f"  mujoco.rollout unavailable: {e!r}")
    return out


# --------------------------------------------------------------------------- (c) closed loop


def _closed_loop(name, substeps, steps):
    world = _make_world(name, substeps)
    X_o = jnp.asarray(X_O)
    cfg = servo.EpisodeConfig(steps=steps, dt=DT)
    controller = servo.make_controller("ekf", X_o, K, DT)

    def detect(k, T_co):
        return detector.synthetic(k, T_co, X_o, K)

    def run(key, tr):
        ep = servo.run(key, tr, world, detect, controller, cfg)
        return ep.converged, ep.T_co_final

    return jax.jit(run)


def bench_closed_loop(name, B, steps, substeps):
    tr = _trials(B)
    f = _closed_loop(name, substeps, steps)
    first, best = _timed(f, jax.random.PRNGKey(0), tr, repeats=2)
    return dict(
        section="c",
        world=name,
        batch=B,
        steps=steps,
        substeps=substeps,
        compile_s=first - best,
        call_s=best,
        trial_steps_per_s=B * steps / best,
    )


# --------------------------------------------------------------------------- (d) cache


def cache_child(spec):
    name, B, steps, substeps = spec.split(":")
    t0 = time.perf_counter()
    f = _closed_loop(name, int(substeps), int(steps))
    tr = _trials(int(B))
    jax.block_until_ready(f(jax.random.PRNGKey(0), tr))
    print(json.dumps(dict(first_result_s=time.perf_counter() - t0)))


def bench_cache(name, B, steps, substeps):
    out = []
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ)
        env["JAX_COMPILATION_CACHE_DIR"] = cache
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
        env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
        cmd = [sys.executable, "-m", "benchmarks.bench_worlds"]
        if ARGS.no_fusion_emitters:
            cmd.append("--no-fusion-emitters")
        cmd += ["--_cache_child", f"{name}:{B}:{steps}:{substeps}"]
        for label in ("cold", "warm"):
            r = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            t = json.loads(r.stdout.strip().splitlines()[-1])["first_result_s"]
            out.append(
                dict(section="d", world=name, batch=B, steps=steps, cache=label, first_result_s=t)
            )
    return out


# --------------------------------------------------------------------------- main


def _print(r):
    keys = [k for k in r if k != "section"]
    print("  " + "  ".join(f"{k}={_fmt(r[k])}" for k in keys), flush=True)


def _fmt(x):
    if isinstance(x, float):
        return f"{x:.4g}"
    return str(x)


def main():
    if ARGS._cache_child:
        cache_child(ARGS._cache_child)
        return
    gpu = ARGS.gpu
    names = ARGS.worlds.split(",")
    skip = set(ARGS.skip.split(",")) if ARGS.skip else set()
    batches = _ints(ARGS.batches, [1024, 16384, 65536] if gpu else [1, 64, 1024])
    mjx_batches = _ints(ARGS.mjx_batches, [1024, 16384] if gpu else [1, 64, 256])
    loop_batches = _ints(ARGS.loop_batches, [1024, 16384] if gpu else [64, 256])
    print(
        f"jax {jax.__version__} on {jax.devices()[0].platform} ({jax.devices()[0].device_kind}), "
        f"{os.cpu_count()} CPUs, {platform.processor() or platform.machine()}; "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}; float32; substeps {ARGS.substeps}",
        flush=True,
    )
    results = []
    if "a" not in skip:
        print("(a) world steps alone", flush=True)
        for name in names:
            for B in mjx_batches if name == "mjx" else batches:
                for how in ("vmap", "lax.map"):
                    if how == "lax.map" and B <= ARGS.chunk and B > 1:
                        continue  # a single chunk is the vmap
                    if how == "lax.map" and B == 1:
                        continue
                    r = bench_world_steps(name, B, how, ARGS.steps, ARGS.substeps, ARGS.chunk)
                    _print(r)
                    results.append(r)
    if "b" not in skip:
        print("(b) C MuJoCo on the same MjModel", flush=True)
        for r in bench_c_mujoco(ARGS.substeps, 256, ARGS.steps):
            _print(r)
            results.append(r)
    if "c" not in skip:
        print(
            "(c) closed loop: EKF-PBVS + synthetic detector + world (servo.run, vmap)", flush=True
        )
        for name in names:
            for B in loop_batches:
                r = bench_closed_loop(name, B, ARGS.loop_steps, ARGS.substeps)
                _print(r)
                results.append(r)
    if ARGS.cache_check:
        print("(d) persistent compilation cache: two fresh processes, one new cache", flush=True)
        for name in names:
            for r in bench_cache(name, loop_batches[0], ARGS.loop_steps, ARGS.substeps):
                _print(r)
                results.append(r)
    if ARGS.json:
        with open(ARGS.json, "w") as f:
            json.dump(
                dict(
                    jax=jax.__version__,
                    device=str(jax.devices()[0].device_kind),
                    xla_flags=os.environ.get("XLA_FLAGS", ""),
                    results=results,
                ),
                f,
                indent=1,
            )


if __name__ == "__main__":
    main()
