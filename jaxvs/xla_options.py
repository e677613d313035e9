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
"""

from __future__ import annotations

__all__ = ["CPU_OPTIONS", "compiler_options"]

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
