"""XLA compiler options for jaxvs's programs: ``jax.jit(f, compiler_options=compiler_options())``.

jaxvs's programs are long chains of tiny operations (6x6 matrices, 9 keypoints) vmapped over
trials. Three of XLA:CPU's defaults (jax 0.10) are tuned for large tensors and cost more than
the arithmetic here:

- ``xla_cpu_experimental_ynn_fusion_type=""``: no YNNPACK fusions (every small f32 reduction
  otherwise becomes a library call);
- ``xla_cpu_multi_thread_eigen=False``: no intra-op Eigen thread pool for small kernels;
- ``xla_cpu_use_fusion_emitters=False``: XLA's classic loop emitters, which vectorise these
  elementwise chains better.

Measured on the 2-core reference machine (BENCHMARKS.md): the EKF episode batch 1024 x 300 steps
goes from 402 to 951-1003 episodes/s, the perception-control step vmapped over 4096 trials from
1.8e5 to 6.9e5 trial-steps/s. The options change only how XLA compiles, not the math: results agree
with the defaults to float rounding (float32: about 1e-5 relative), which can flip a trial that
ends at a success threshold.

:func:`compiler_options` returns them on the CPU backend and ``None`` elsewhere (GPU programs keep
XLA's defaults). jaxvs's own entry points (``jaxvs.evaluation``, the bridge server, the
benchmarks) compile with them; pass them to your own ``jax.jit`` of ``servo.run`` the same way.

:func:`sync_dispatch` is a process-wide runtime setting for loops that make one small call at a
time (a real-time servo loop, ``jaxvs serve``): JAX's CPU client then runs each program on the
calling thread instead of handing it to a worker thread and waking the caller when it is done.
One perception-control step (``benchmarks/bench_step.py``, float32, one trial): 120 us with
JAX's default asynchronous dispatch, 35 us with it off. It must be called before JAX's first
computation (JAX reads it once, when it creates the CPU client). It sets the JAX option
``jax_cpu_enable_async_dispatch`` to False; jax 0.10 does not read that option from the
environment, so ``JAX_CPU_ENABLE_ASYNC_DISPATCH=false`` has no effect.

:func:`full_precision` wraps a function so that the matrix products it traces run at full
float32 precision on every backend (a GPU's default is TF32); jaxvs's numeric modules apply it
to their public functions, and ``keypoint_net`` to its voting and evaluation.
"""

from __future__ import annotations

__all__ = ["CPU_OPTIONS", "compiler_options", "sync_dispatch", "full_precision"]

CPU_OPTIONS: dict = {
    "xla_cpu_experimental_ynn_fusion_type": "",
    "xla_cpu_multi_thread_eigen": False,
    "xla_cpu_use_fusion_emitters": False,
}


def compiler_options(backend: str | None = None) -> dict | None:
    """:data:`CPU_OPTIONS` (a fresh dict) if ``backend`` (default: JAX's default backend) is
    ``"cpu"``, else ``None`` (XLA's defaults)."""
    if backend is None:
        import jax

        backend = jax.default_backend()
    return dict(CPU_OPTIONS) if backend == "cpu" else None


def sync_dispatch(enabled: bool = True) -> None:
    """Run CPU programs inline on the calling thread (``enabled``) or, as JAX does by default,
    asynchronously on a worker thread; process-wide (``jax_cpu_enable_async_dispatch``).

    Raises:
      RuntimeError: JAX has already created its backends with the other setting (call this
        before the first JAX computation: the setting would silently have no effect).
    """
    import jax
    from jax._src import xla_bridge

    want_async = not enabled
    if want_async == jax.config.values["jax_cpu_enable_async_dispatch"]:
        return
    if xla_bridge.backends_are_initialized():
        raise RuntimeError(
            "sync_dispatch must be called before JAX's first computation: the CPU client "
            f"already exists with jax_cpu_enable_async_dispatch={not want_async}, and JAX "
            "reads the setting only when it creates the client"
        )
    jax.config.update("jax_cpu_enable_async_dispatch", want_async)


def full_precision(fn):
    """``fn`` with every matrix product it traces at full float32 precision.

    XLA's default precision for float32 products on a GPU is TF32 (a 10-bit mantissa, about 3
    significant digits), which a filter, a PnP and the Lie-group maps cannot afford: on an H200,
    ``jaxvs eval-keypoints --object zigzag`` scored 1.3 % of its PnP poses within 5 px at the
    default against 17.3 % at full precision (16.7 % on a CPU), from the same keypoints. The
    wrapper sets ``jax.default_matmul_precision("highest")`` while ``fn`` runs, i.e. while it is
    traced: products the caller writes outside ``fn`` keep the caller's precision, and nothing
    global changes. On a CPU, float32 products are full precision either way.
    """
    import functools

    import jax

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.default_matmul_precision("highest"):
            return fn(*args, **kwargs)

    return wrapped
