"""``benchmarks/bench_step.py``: its pre-timing check (the jitted step against
``benchmarks/numpy_reference.py`` in float64, 1e-6 relative) holds with either velocity Jacobian,
``main`` hands ``--jacobian`` and ``--dtypes`` to the step, and the whole benchmark runs at a tiny
size. A smoke test of the benchmark, not a timing: nothing here reads the figures it prints."""

import os
import pathlib
import subprocess
import sys

import jax.numpy as jnp
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import bench_step  # noqa: E402

TINY = ["--quick", "--batches", "64", "--chunk", "0", "--scan-trials", "8", "--scan-steps", "5"]
TINY += ["--numpy-trials", "10"]
OUTPUTS = {"t", "C", "P", "v", "Sigma_v", "h", "J"}


@pytest.mark.slow
@pytest.mark.parametrize("jacobian", ["jacfwd", "analytic"])
def test_the_step_agrees_with_numpy_in_float64(monkeypatch, jacobian):
    monkeypatch.setitem(bench_step.STEP, "jacobian", jacobian)
    pool, X_o, K = bench_step.make_pool(8)
    worst = bench_step.agreement(pool, X_o, K, jnp.float64, 8)
    assert set(worst) == OUTPUTS
    assert all(v <= 1e-6 for v in worst.values()), worst


def test_main_runs_each_dtype_with_the_jacobian_asked(monkeypatch, capsys):
    seen = []
    monkeypatch.setitem(bench_step.STEP, "jacobian", "jacfwd")
    monkeypatch.setattr(bench_step, "apply_xla_arguments", lambda opts: None)
    monkeypatch.setattr(bench_step, "make_pool", lambda: ("pool", "X_o", "K"))
    monkeypatch.setattr(
        bench_step, "run_dtype", lambda name, *a: seen.append((name, bench_step.STEP["jacobian"]))
    )
    bench_step.main(["--jacobian", "analytic", "--dtypes", "float64", "float32"])
    assert seen == [("float64", "analytic"), ("float32", "analytic")]


@pytest.mark.slow
def test_the_benchmark_runs_at_a_tiny_size():
    """The whole benchmark, in float64 so that its agreement check (an assertion, a non-zero
    exit if it fails) runs, with the Jacobian that is not the default."""
    cmd = [sys.executable, "-m", "benchmarks.bench_step", *TINY, "--dtypes", "float64"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [*cmd, "--jacobian", "analytic"], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
