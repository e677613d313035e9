"""The batched Monte-Carlo evaluation: end to end through the CLI, deterministic by seed, and the
sharded path equal to one device.

Sizes are tiny (a few trials, short episodes); each configuration compiles once per process.
"""

import json
import math
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvs import cli, evaluation, metrics, servo

STEPS = 150
CFG = servo.EpisodeConfig(steps=STEPS)
# One configuration (object list aside) for every in-process run: one compile per method.
SMALL = dict(object_names=["gear"], conditions=["normal", "adverse"], trials=5, chunk=4)


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    argv = [
        "evaluate",
        "--objects",
        "gear,zigzag",
        "--methods",
        "ekf,pbvs",
        "--conditions",
        "normal,adverse",
        "--trials",
        "3",
        "--steps",
        str(STEPS),
        "--chunk",
        "4",
        "--out",
        str(out),
        "--quiet",
    ]
    rc = cli.main(argv)
    return rc, out


@pytest.mark.slow
def test_cli_evaluate_exits_zero_and_writes_the_summary(cli_run):
    rc, out = cli_run
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["objects"] == ["gear", "zigzag"]
    assert summary["world"] == "free"  # the CPU default
    for cond in ("normal", "adverse"):
        for m in ("ekf", "pbvs"):
            entry = summary["results"][cond][m]
            assert entry["n_trials"] == 6
            # SR and its interval are those of the successes counted
            k = entry["n_success"]
            assert entry["sr"] == k / 6
            lo, hi = metrics.wilson_interval(k, 6)
            assert entry["sr_ci"] == [pytest.approx(float(lo)), pytest.approx(float(hi))]
            assert set(entry["per_object"]) == {"gear", "zigzag"}
    assert summary["results"]["normal"]["ekf"]["sr"] > 0.0
    assert summary["v_tol_lin"] == 5e-3  # the stop tolerance it ran with (the default)


@pytest.mark.slow
def test_cli_evaluate_writes_the_figures(cli_run):
    _, out = cli_run
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert len(pngs) >= 3, pngs
    assert all((out / p).stat().st_size > 1000 for p in pngs)


def test_cli_rejects_unknown_method_and_object(capsys):
    assert cli.main(["evaluate", "--methods", "ekf,nope", "--quiet"]) == 2
    assert "--methods" in capsys.readouterr().err
    assert cli.main(["evaluate", "--objects", "teapot", "--quiet"]) == 2
    assert "--objects" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--conditions", "foggy"], "--conditions"),
        (["--conditions", ","], "--conditions"),
        (["--objects", "gear,gear"], "must not repeat"),
        (["--trials", "0"], "--trials"),
        (["--steps", "0"], "--steps"),
    ],
)
def test_cli_rejects_bad_lists_and_counts_with_a_message_not_a_traceback(argv, message, capsys):
    assert cli.main(["evaluate", *argv, "--quiet"]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, message",
    [(["--persistent", "1.5"], "--persistent"), (["--persistent", "-0.5"], "--persistent"),
     (["--persistent", "0.5", "--detector", "network"], "--persistent")],
)  # fmt: skip
def test_cli_rejects_a_persistent_fraction_outside_its_range_or_detector(argv, message, capsys):
    assert cli.main(["evaluate", *argv, "--quiet"]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("bad", ["0", "-0.001", "nan"])
def test_cli_rejects_a_stop_tolerance_that_is_not_positive(bad, capsys):
    assert cli.main(["evaluate", "--v-tol-lin", bad, "--quiet"]) == 2
    assert "--v-tol-lin must be > 0" in capsys.readouterr().err


def test_cli_desired_choices_are_the_engines():
    e = cli.build_parser()._subparsers._group_actions[0].choices["evaluate"]
    (action,) = [a for a in e._actions if a.dest == "desired"]
    assert tuple(action.choices) == servo.DESIRED and action.default == "given"


@pytest.mark.slow
def test_persistent_noise_changes_the_episodes_and_the_default_is_white_noise():
    key = jax.random.PRNGKey(5)
    white = evaluation.evaluate(key, methods=["ekf"], cfg=CFG, **SMALL)[1]["ekf"]
    same = evaluation.evaluate(
        key, methods=["ekf"], cfg=CFG, detector=evaluation.SceneDetector(), **SMALL
    )[1]["ekf"]
    held = evaluation.evaluate(
        key, methods=["ekf"], cfg=CFG, detector=evaluation.SceneDetector(1.0), **SMALL
    )[1]["ekf"]
    np.testing.assert_array_equal(white["path"], same["path"])
    assert not np.allclose(white["path"], held["path"])


def test_same_seed_same_numbers_different_seed_different_trials():
    a = evaluation.evaluate(jax.random.PRNGKey(5), methods=["ekf"], cfg=CFG, **SMALL)[1]["ekf"]
    b = evaluation.evaluate(jax.random.PRNGKey(5), methods=["ekf"], cfg=CFG, **SMALL)[1]["ekf"]
    c = evaluation.evaluate(jax.random.PRNGKey(6), methods=["ekf"], cfg=CFG, **SMALL)[1]["ekf"]
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not np.allclose(a["path"], c["path"])


def test_batch_nests_objects_then_conditions_then_trials():
    batch = evaluation.make_batch(jax.random.PRNGKey(0), ["gear", "pipe"], ["normal", "adverse"], 3)
    np.testing.assert_array_equal(batch.object_id, [0] * 6 + [1] * 6)
    np.testing.assert_array_equal(batch.adverse, ([False] * 3 + [True] * 3) * 2)
    assert batch.X_o.shape == (12, 9, 3)
    assert bool(jnp.all(batch.scenario.in_view))


def test_a_trial_is_the_same_in_any_batch_that_holds_it():
    key = jax.random.PRNGKey(0)
    whole = evaluation.make_batch(key, ["gear", "pipe"], ["normal", "adverse"], 3)
    alone = evaluation.make_batch(key, ["pipe"], ["adverse"], 2)  # pipe adverse, trials 0-1
    rows = jax.tree.map(lambda x: x[9:11], whole)
    for name in ("scenario", "X_o", "trial_id", "adverse"):
        leaves = jax.tree.leaves(getattr(rows, name)), jax.tree.leaves(getattr(alone, name))
        for a, b in zip(*leaves, strict=True):
            np.testing.assert_array_equal(a, b, err_msg=name)


def test_trial_ids_name_object_condition_and_index():
    import zlib

    batch = evaluation.make_batch(jax.random.PRNGKey(0), ["gear"], ["adverse", "normal"], 2)
    ids = np.asarray(batch.trial_id)
    assert ids.dtype == np.uint32
    np.testing.assert_array_equal(ids[:, 0], [zlib.crc32(b"gear")] * 4)
    np.testing.assert_array_equal(
        ids[:, 1], [zlib.crc32(b"adverse")] * 2 + [zlib.crc32(b"normal")] * 2
    )
    np.testing.assert_array_equal(ids[:, 2], [0, 1, 0, 1])


def test_trials_of_one_condition_differ_from_each_other():
    batch = evaluation.make_batch(jax.random.PRNGKey(0), ["gear"], ["normal"], 4)
    T = np.asarray(batch.scenario.T_co).reshape(4, -1)
    assert len({tuple(np.round(r, 6)) for r in T}) == 4


@pytest.mark.slow
def test_run_method_scores_a_trial_the_same_in_any_batch_that_holds_it():
    key_b, key_r = jax.random.split(jax.random.PRNGKey(2))
    whole = evaluation.make_batch(
        key_b, **{k: SMALL[k] for k in ("conditions", "trials")}, object_names=SMALL["object_names"]
    )
    alone = evaluation.make_batch(key_b, SMALL["object_names"], ["adverse"], 2)
    kw = dict(cfg=CFG, chunk=SMALL["chunk"])
    a = evaluation.run_method("ekf", whole, key_r, **kw)[0]
    b = evaluation.run_method("ekf", alone, key_r, **kw)[0]
    # The same scene and noise: the same outcome, and figures equal to float32 rounding (XLA
    # may round a trial differently at another lane of a vectorised chunk).
    for k in ("success", "converged", "steps"):
        np.testing.assert_array_equal(a[k][5:7], b[k], err_msg=k)
    for k in ("te", "re", "add", "path"):
        np.testing.assert_allclose(a[k][5:7], b[k], rtol=1e-3, atol=1e-6, err_msg=k)


def test_trial_keys_rejects_ids_that_are_not_triples():
    with pytest.raises(ValueError, match="trial_id"):
        evaluation.trial_keys(jax.random.PRNGKey(0), np.zeros((4, 2), np.uint32))


def test_make_batch_rejects_zero_trials():
    with pytest.raises(ValueError, match="trials"):
        evaluation.make_batch(jax.random.PRNGKey(0), ["gear"], ["normal"], 0)


def test_part_names_are_case_insensitive_as_objects_get_reads_them():
    key = jax.random.PRNGKey(0)
    upper = evaluation.make_batch(key, ["Gear"], ["normal"], 2)
    lower = evaluation.make_batch(key, ["gear"], ["normal"], 2)
    np.testing.assert_array_equal(upper.trial_id, lower.trial_id)
    for a, b in zip(jax.tree.leaves(upper), jax.tree.leaves(lower), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "names, conditions, match",
    [
        (["gear", "gear"], ["normal"], r"^object_names must not repeat a name"),
        (["Gear", "gear"], ["normal"], r"^object_names must not repeat a name"),
        (["gear"], ["normal", "normal"], r"^conditions must not repeat a name"),
        ([], ["normal"], r"^object_names must name at least one"),
        (["gear"], [], r"^conditions must name at least one"),
    ],
)
def test_make_batch_refuses_empty_or_repeated_names_naming_the_argument(names, conditions, match):
    with pytest.raises(ValueError, match=match):
        evaluation.make_batch(jax.random.PRNGKey(0), names, conditions, 1)


def test_evaluate_refuses_repeated_objects_naming_object_names():
    with pytest.raises(ValueError, match=r"^object_names must not repeat a name"):
        evaluation.evaluate(jax.random.PRNGKey(0), ["gear", "gear"], ["ekf"], ["normal"], 1)


@pytest.mark.slow
def test_list_and_array_options_run_as_the_tuple_they_hold():
    batch = evaluation.make_batch(jax.random.PRNGKey(1), ["gear"], ["normal"], 1)
    floor = (2e-3, 2e-3, 2e-3, 0.03, 0.03, 0.03)
    kw = dict(cfg=servo.EpisodeConfig(steps=20), keep=0)
    ref = evaluation.run_method(
        "ekf", batch, jax.random.PRNGKey(0), options={"P0_floor": floor}, **kw
    )
    for value in (list(floor), np.array(floor)):
        sc = evaluation.run_method(
            "ekf", batch, jax.random.PRNGKey(0), options={"P0_floor": value}, **kw
        )
        for k in ref[0]:
            np.testing.assert_array_equal(sc[0][k], ref[0][k], err_msg=k)


def test_an_unhashable_option_is_an_error_naming_it():
    batch = evaluation.make_batch(jax.random.PRNGKey(1), ["gear"], ["normal"], 1)
    with pytest.raises(ValueError, match=r"options\['slowdown'\] must be hashable"):
        evaluation.run_method("ekf", batch, jax.random.PRNGKey(0), options={"slowdown": {}})


def test_unknown_world_and_method_raise():
    batch = evaluation.make_batch(jax.random.PRNGKey(1), ["gear"], ["normal"], 1)
    with pytest.raises(ValueError, match="world"):
        evaluation.run_method("ekf", batch, jax.random.PRNGKey(0), world="moon")
    with pytest.raises(ValueError, match="method"):
        evaluation.run_method("kalman", batch, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="conditions"):
        evaluation.make_batch(jax.random.PRNGKey(1), ["gear"], ["foggy"], 1)


def test_default_world_is_free_on_cpu_and_mjx_on_accelerators():
    assert evaluation.default_world("cpu") == "free"
    assert evaluation.default_world("gpu") == "mjx"


_SHARDED = textwrap.dedent(
    """
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from jaxvs import evaluation, servo
    assert len(jax.devices()) == 4, jax.devices()
    _, scores, _, _ = evaluation.evaluate(
        jax.random.PRNGKey(5), ["gear"], ["ekf"], ["normal", "adverse"], 5,
        cfg=servo.EpisodeConfig(steps=STEPS), chunk=4,
    )
    json.dump({k: np.asarray(v).tolist() for k, v in scores["ekf"].items()}, sys.stdout)
    """
).replace("STEPS", str(STEPS))


@pytest.mark.slow
def test_sharded_over_four_cpu_devices_equals_one_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    env.pop("JAX_PLATFORMS", None)
    r = subprocess.run(
        [sys.executable, "-c", _SHARDED], env=env, capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 0, r.stderr[-3000:]
    sharded = json.loads(r.stdout)
    one = evaluation.evaluate(jax.random.PRNGKey(5), methods=["ekf"], cfg=CFG, **SMALL)[1]["ekf"]
    for k in ("success", "converged", "steps"):
        np.testing.assert_array_equal(np.asarray(sharded[k]), one[k], err_msg=k)
    # float32 episodes of 150 steps: the two programs round differently and the closed loop
    # carries it (up to about 1e-4 relative). Decisions above are exact; values agree to 10 um.
    for k in ("te", "add", "path"):
        np.testing.assert_allclose(np.asarray(sharded[k]), one[k], rtol=1e-3, atol=1e-5, err_msg=k)
    np.testing.assert_allclose(np.asarray(sharded["re"]), one["re"], rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(np.asarray(sharded["lr"]), one["lr"], rtol=1e-3)


# Shards: run_objects


def _per_object_detectors(names):
    return {o: (evaluation.scene_detector, None) for o in names}


@pytest.fixture(scope="module")
def shards():
    """The same two-part evaluation whole and as two one-part shards."""
    kw = dict(cfg=CFG, chunk=4, detectors=_per_object_detectors(["gear", "pipe"]))
    args = (jax.random.PRNGKey(3), ["gear", "pipe"], ["ekf"], ["normal", "adverse"], 2)
    whole = evaluation.evaluate(*args, **kw)
    parts = [evaluation.evaluate(*args, run_objects=[o], **kw) for o in ("gear", "pipe")]
    return whole, parts


def test_a_shard_runs_exactly_the_trials_of_the_whole_evaluation(shards):
    (_, whole, _, batch), parts = shards
    obj_id = np.asarray(batch.object_id)
    for i, (_, sc, _, _) in enumerate(parts):
        sel = obj_id == i
        for k in ("success", "te", "re", "lr", "steps"):
            np.testing.assert_array_equal(sc["ekf"][k][sel], whole["ekf"][k][sel], err_msg=k)
        assert not sc["ekf"]["success"][~sel].any()  # the other part's trials did not run


def test_a_shards_summary_covers_its_own_objects_only(shards):
    (whole, *_), parts = shards
    gear = parts[0][0]
    assert gear["run_objects"] == ["gear"] and "run_objects" not in whole
    for cond in ("normal", "adverse"):
        entry = gear["results"][cond]["ekf"]
        assert entry["n_trials"] == 2
        assert entry["per_object"]["pipe"]["n_trials"] == 0
        assert entry["per_object"]["gear"] == whole["results"][cond]["ekf"]["per_object"]["gear"]


def test_summarize_scores_of_merged_shards_is_the_whole_summary(shards):
    (whole, _, _, batch), parts = shards
    obj_id = np.asarray(batch.object_id)
    merged = {
        k: np.where(obj_id == 0, parts[0][1]["ekf"][k], parts[1][1]["ekf"][k])
        for k in parts[0][1]["ekf"]
        if parts[0][1]["ekf"][k].shape == obj_id.shape
    }
    results = evaluation.summarize_scores(
        {"ekf": merged}, obj_id, batch.adverse, ["gear", "pipe"], ["normal", "adverse"]
    )
    assert results == whole["results"]


def test_the_table_counts_trials_whose_teach_found_no_pose(shards):
    (whole, scores, _, batch), _ = shards
    sc = {k: np.array(v) for k, v in scores["ekf"].items()}
    sc["teach_ok"][:3] = False  # three trials of the first object, normal conditions
    results = evaluation.summarize_scores(
        {"ekf": sc}, batch.object_id, batch.adverse, ["gear", "pipe"], ["normal", "adverse"]
    )
    assert results["normal"]["ekf"]["teach_failed"] == 2  # trials per condition and object
    assert results["adverse"]["ekf"]["teach_failed"] == 1
    assert whole["results"]["normal"]["ekf"]["teach_failed"] == 0
    table = evaluation.format_table({**whole, "results": results})
    assert (
        "teach-by-showing found no pose (episode aborted, counted as failure): ekf 2 trials"
        in table
    )
    assert "ekf 1 trial" in table
    assert "teach-by-showing" not in evaluation.format_table(whole)


def test_the_summary_counts_trials_that_start_out_of_view(shards):
    (whole, _, _, batch), _ = shards
    assert whole["start_not_in_view"] == {"normal": 0, "adverse": 0}  # the sampler found all
    assert "out of view" not in evaluation.format_table(whole)
    table = evaluation.format_table({**whole, "start_not_in_view": {"normal": 0, "adverse": 2}})
    assert "adverse conditions (2 trials start with keypoints out of view)" in table


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(run_objects=["cat"]), "run_objects must be a non-empty subset"),
        (dict(run_objects=[]), "run_objects must be a non-empty subset"),
        (dict(run_objects=["gear"], detectors=None), "run_objects needs detectors"),
    ],
)
def test_run_objects_is_checked(kw, match):
    kw = {"detectors": _per_object_detectors(["gear", "pipe"]), **kw}
    with pytest.raises(ValueError, match=match):
        evaluation.evaluate(
            jax.random.PRNGKey(0), ["gear", "pipe"], ["ekf"], ["normal"], 1, cfg=CFG, **kw
        )


@pytest.mark.slow
def test_a_shard_needs_detectors_only_for_its_own_objects():
    summary = evaluation.evaluate(
        jax.random.PRNGKey(0), ["gear", "pipe"], ["ekf"], ["normal"], 1, cfg=CFG, chunk=4,
        detectors=_per_object_detectors(["pipe"]), run_objects=["pipe"],
    )[0]  # fmt: skip
    assert summary["results"]["normal"]["ekf"]["n_trials"] == 1


def test_the_ekf_method_is_initialised_robustly_and_ekf_plain_init_by_the_plain_pnp():
    family, opts = evaluation.METHODS["ekf"]
    assert family == "ekf" and opts == {"gate": 0.99, "init_robust": "cauchy"}
    assert evaluation.METHODS["ekf-plain-init"] == ("ekf", {"gate": 0.99})
    # The ablation pairs differ from ekf in one option each.
    assert evaluation.METHODS["ekf-nogate"][1] == {**opts, "gate": None}
    assert evaluation.METHODS["ekf-paper"][1] == {**opts, "gate": None, "propagation": "paper"}


# The camera-pose rule beside the ADD rule


def _camera_rate(sc, sel, te_max, re_max_deg):
    """``(successes, trials)`` of the camera rule among ``sel``, counted by hand from the
    per-trial TE, RE and convergence."""
    ok = sc["converged"].astype(bool) & (sc["te"] <= te_max)
    ok &= sc["re"] <= math.radians(re_max_deg)
    return int(np.sum(ok & sel)), int(np.sum(sel))


def _without_camera(entry: dict) -> dict:
    """A summary entry (and its per-object entries) without ``sr_camera`` and its interval."""
    out = {k: v for k, v in entry.items() if not k.startswith("sr_camera")}
    if "per_object" in out:
        out["per_object"] = {o: _without_camera(e) for o, e in out["per_object"].items()}
    return out


@pytest.fixture(scope="module")
def camera_rule(shards):
    """The whole evaluation of ``shards`` again (no new compile: the thresholds are arguments),
    with thresholds between the trials' own errors: ``te_max`` halfway between the two largest
    TEs (trial ``i`` has the largest), ``re_max_deg`` halfway between the two largest REs of the
    other trials (trial ``j`` has the largest), so only ``i`` and ``j`` fail, ``j`` on RE alone."""
    (_, scores, _, _), _ = shards
    te, re = scores["ekf"]["te"].astype(float), scores["ekf"]["re"].astype(float)
    by_te = np.argsort(te)
    i = int(by_te[-1])
    te_max = float(0.5 * (te[by_te[-1]] + te[by_te[-2]]))
    by_re = [int(k) for k in np.argsort(re) if k != i]
    j = by_re[-1]
    re_max_deg = math.degrees(0.5 * (re[by_re[-1]] + re[by_re[-2]]))
    kw = dict(cfg=CFG, chunk=4, detectors=_per_object_detectors(["gear", "pipe"]))
    args = (jax.random.PRNGKey(3), ["gear", "pipe"], ["ekf"], ["normal", "adverse"], 2)
    out = evaluation.evaluate(*args, te_max=te_max, re_max_deg=re_max_deg, **kw)
    return out, te_max, re_max_deg, (i, j)


def _check_camera_rates(summary, sc, batch, te_max, re_max_deg):
    obj_id, adverse = np.asarray(batch.object_id), np.asarray(batch.adverse)
    for cond in ("normal", "adverse"):
        sel = adverse == (cond == "adverse")
        entry = summary["results"][cond]["ekf"]
        k, n = _camera_rate(sc, sel, te_max, re_max_deg)
        assert entry["sr_camera"] == k / n
        lo, hi = metrics.wilson_interval(k, n)
        assert entry["sr_camera_ci"] == [pytest.approx(float(lo)), pytest.approx(float(hi))]
        for o, name in enumerate(["gear", "pipe"]):
            k, n = _camera_rate(sc, sel & (obj_id == o), te_max, re_max_deg)
            assert entry["per_object"][name]["sr_camera"] == k / n
            assert entry["per_object"][name]["sr_camera_ci"] == [
                pytest.approx(float(x)) for x in metrics.wilson_interval(k, n)
            ]


def test_sr_camera_is_the_count_of_trials_within_the_default_thresholds(shards):
    (whole, scores, _, batch), _ = shards
    assert whole["te_max"] == 0.010 and whole["re_max_deg"] == 5.0
    _check_camera_rates(whole, scores["ekf"], batch, 0.010, 5.0)


def test_sr_camera_follows_the_thresholds_given_and_nothing_else_does(shards, camera_rule):
    (whole, scores, _, batch), _ = shards
    (summary, cam_scores, _, _), te_max, re_max_deg, (i, j) = camera_rule
    assert summary["te_max"] == te_max and summary["re_max_deg"] == re_max_deg
    sc = cam_scores["ekf"]
    # The same episodes: every other score is the default run's.
    for key in scores["ekf"]:
        if key != "success_camera":
            np.testing.assert_array_equal(sc[key], scores["ekf"][key], err_msg=key)
    # Trials i (TE) and j (RE alone) fail; the rest pass.
    assert sc["converged"].all() and sc["te"][j] <= te_max
    expected = np.ones(len(sc["te"]), bool)
    expected[[i, j]] = False
    np.testing.assert_array_equal(sc["success_camera"], expected)
    _check_camera_rates(summary, sc, batch, te_max, re_max_deg)
    # Only the camera rule's rates move; SR (the ADD rule) and the rest are the default run's.
    for cond in ("normal", "adverse"):
        entry, before = summary["results"][cond]["ekf"], whole["results"][cond]["ekf"]
        assert _without_camera(entry) == _without_camera(before)
    table = evaluation.format_table(summary)
    assert "SR cam % [95% CI]" in table
    entry = summary["results"]["normal"]["ekf"]
    sr, (lo, hi) = 100 * entry["sr"], (100 * x for x in entry["sr_ci"])
    cam, (c_lo, c_hi) = 100 * entry["sr_camera"], (100 * x for x in entry["sr_camera_ci"])
    assert f" {sr:5.1f} [{lo:4.1f}, {hi:4.1f}]" in table
    assert f" {cam:5.1f} [{c_lo:4.1f}, {c_hi:4.1f}]" in table


def test_the_table_shows_no_camera_rate_for_summaries_without_it(shards):
    (whole, *_), _ = shards
    results = {
        cond: {m: _without_camera(e) for m, e in res.items()}
        for cond, res in whole["results"].items()
    }
    row = evaluation.format_table({**whole, "results": results}).splitlines()[2].split()
    assert row[0] == "ekf" and row[4] == "n/a", row  # ekf, SR and its two bounds, then SR cam


@pytest.mark.parametrize(
    "kw, match",
    [(dict(te_max=-1.0), r"^te_max must be"), (dict(te_max=float("nan")), r"^te_max must be"),
     (dict(re_max_deg=0.0), r"^re_max_deg must be"), (dict(re_max_deg=200.0), r"^re_max_deg must be")],
)  # fmt: skip
def test_evaluate_refuses_bad_camera_thresholds_before_running(kw, match):
    with pytest.raises(ValueError, match=match):
        evaluation.evaluate(jax.random.PRNGKey(0), ["gear"], ["ekf"], ["normal"], 1, cfg=CFG, **kw)
