"""experiments/keypoint_noise.py: ``main(["--quick", "--out", tmp])`` sweeps the synthetic
detector's noise under both noise models and writes its JSON and figure; ``with_noise`` changes
the noise and nothing else."""

import dataclasses
import pathlib
import sys

import jax
import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from helpers import assert_picture, assert_rate, run_experiment  # noqa: E402

from experiments import keypoint_noise  # noqa: E402
from jaxvs import evaluation  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    return run_experiment(keypoint_noise, tmp_path_factory, "keypoint_noise", "keypoint_noise.json")


def test_with_noise_sets_sigma_and_leaves_the_rest_of_the_batch_alone():
    batch = evaluation.make_batch(jax.random.PRNGKey(0), ["gear"], ["normal", "adverse"], 3)
    b = keypoint_noise.with_noise(batch, 7.0)
    np.testing.assert_array_equal(b.scenario.conditions.sigma_px, np.full(6, 7.0, np.float32))
    same = dataclasses.replace(b.scenario.conditions, sigma_px=batch.scenario.conditions.sigma_px)
    for x, y in zip(jax.tree.leaves((same, b.scenario.T_co, b.X_o)),
                    jax.tree.leaves((batch.scenario.conditions, batch.scenario.T_co, batch.X_o)),
                    strict=True):  # fmt: skip
        np.testing.assert_array_equal(x, y)


def test_the_sweep_covers_every_model_condition_method_and_sigma(sweep):
    rc, out, d = sweep
    assert rc == 0
    assert d["sigma_px"] == list(keypoint_noise.SIGMAS_QUICK)
    assert d["network_px_240"] == [s / 2 for s in d["sigma_px"]]
    assert set(d["results"]) == set(keypoint_noise.MODELS)
    for model in d["results"].values():
        for cond in ("normal", "adverse"):
            for m in keypoint_noise.METHODS:
                rows = model[cond][m]
                assert len(rows) == len(d["sigma_px"])
                for r in rows:
                    assert_rate(r, 5)
    assert_picture(out / "keypoint_noise.png")


def test_the_small_noise_end_converges_in_normal_conditions(sweep):
    ekf = sweep[2]["results"]["white"]["normal"]["ekf"]
    assert ekf[0]["sr"] >= 0.6  # sigma 1 px: Table I's own noise


def test_the_inflation_part_reports_sr_and_sigma_v_coverage(sweep):
    rows = sweep[2]["inflation"]
    got = [(r["sigma_px"], r["q_inflation"]) for r in rows]
    assert got == [(s, k) for s in keypoint_noise.INFLATION_SIGMAS_QUICK
                   for k in keypoint_noise.INFLATIONS_QUICK]  # fmt: skip
    sweep_sigmas = sweep[2]["sigma_px"]
    persistent = sweep[2]["results"]["persistent"]
    for r in rows:
        for cond in ("normal", "adverse"):
            sr = r[cond]["sr"]
            assert 5 * sr == pytest.approx(round(5 * sr))  # a rate of the condition's 5 trials
            if r["q_inflation"] == 1.0 and r["sigma_px"] in sweep_sigmas:
                # Uninflated, it is the sweep's persistent-noise EKF-PBVS at that noise.
                same = persistent[cond]["ekf"][sweep_sigmas.index(r["sigma_px"])]
                assert r[cond]["sr"] == same["sr"]
    # Inflating Q widens Sigma_v, so the coverage rises (full size: 9.9 -> 89.8 % at 1 px).
    assert rows[-1]["normal"]["sigma_v_coverage_95"] > rows[0]["normal"]["sigma_v_coverage_95"]
