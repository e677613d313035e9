"""``benchmarks/bench_step.py`` at a tiny size: it runs with either velocity Jacobian, and its
pre-timing check (the jitted step against ``benchmarks/numpy_reference.py`` in float64, 1e-6
relative, an assertion) passes. A smoke test of the benchmark, not a timing: nothing here reads
the figures it prints."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--quick", "--batches", "64", "--chunk", "0", "--scan-trials", "8", "--scan-steps", "5"]
TINY += ["--numpy-trials", "10"]


@pytest.mark.slow
@pytest.mark.parametrize("jacobian", ["jacfwd", "analytic"])
def test_bench_step_agrees_with_numpy_in_float64_and_runs(jacobian):
    cmd = [sys.executable, "-m", "benchmarks.bench_step", *TINY, "--dtypes", "float64"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [*cmd, "--jacobian", jacobian], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert f"velocity Jacobian: {jacobian}" in out.stdout
    assert "agreement JAX vs NumPy, float64, 32 trials" in out.stdout
    assert "(c) jit(vmap(scan 5 steps)) over 8 trials" in out.stdout
