"""Table I (synthetic) and the experiments' helpers: ``main(["--quick", "--out", tmp])`` exits 0
and writes its JSON with the expected keys and sane values. Quick sizes share the episode
configuration of tests/test_evaluation.py (150 steps, chunks of 4); the experiments are split over
files so the test workers share them out."""

import json
import math
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from helpers import assert_picture, assert_wilson_interval, run_experiment  # noqa: E402

from experiments import _common, table1_synthetic  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def table1(tmp_path_factory):
    return run_experiment(table1_synthetic, tmp_path_factory, "table1", "table1.json")


# Table I


def test_table1_exits_zero_with_every_method_and_condition(table1):
    rc, _, s = table1
    assert rc == 0
    assert set(s["results"]) == {"normal", "adverse"}
    for cond in ("normal", "adverse"):
        assert set(s["results"][cond]) == {"ibvs", "pbvs", "ekf"}


def test_table1_rates_are_the_counts_with_their_wilson_intervals(table1):
    """Each method's SR is its successes over its trials, with the 95 % Wilson interval of
    those counts; the per-object counts add up to the condition's."""
    for res in table1[2]["results"].values():
        for e in res.values():
            assert e["n_trials"] == 5
            assert e["sr"] == e["n_success"] / e["n_trials"]
            assert_wilson_interval(e["sr_ci"], e["n_success"], e["n_trials"])
            k_camera = round(e["sr_camera"] * e["n_trials"])
            assert e["sr_camera"] == k_camera / e["n_trials"]
            assert_wilson_interval(e["sr_camera_ci"], k_camera, e["n_trials"])
            per_object = e["per_object"].values()
            assert sum(o["n_trials"] for o in per_object) == e["n_trials"]
            assert sum(o["n_success"] for o in per_object) == e["n_success"]


def test_table1_carries_the_papers_numbers(table1):
    paper = table1[2]["paper"]
    assert paper == json.loads(json.dumps(_common.PAPER_TABLE1))
    assert paper["adverse"]["ekf"]["sr"] == pytest.approx(0.8261)


def test_table1_errors_are_millimetres_and_degrees_scale(table1):
    e = table1[2]["results"]["normal"]["ekf"]
    assert e["sr"] > 0
    assert 0 < e["te_mean"] < 0.02 and 0 <= e["re_mean"] < math.radians(5)
    assert_picture(table1[1] / "table1_sr.png")


@pytest.fixture(scope="module")
def table1_arm(tmp_path_factory):
    """EKF-PBVS alone at the quick sizes on the kinematic Panda: the fixture above's EKF-PBVS
    trials, seed and noise, on the arm (one compile of the arm's episode)."""
    out = tmp_path_factory.mktemp("table1_arm")
    rc = table1_synthetic.main(["--quick", "--methods", "ekf", "--world", "arm", "--out", str(out)])
    return rc, out, json.loads((out / "table1_arm.json").read_text())


def test_table1_on_the_arm_names_its_world_and_its_own_file(table1_arm):
    rc, out, s = table1_arm
    assert rc == 0 and s["world"] == "arm"
    assert not (out / "table1.json").exists()  # the free camera's table is not overwritten
    assert (out / "table1_arm_sr.png").exists()
    assert list(s["methods"]) == ["ekf"] and s["results"]["normal"]["ekf"]["n_trials"] == 5
    for cond in ("normal", "adverse"):
        u = s["unreachable"][cond]
        assert u["trials"] == sum(u["per_object"].values()) == round(5 * (1 - s["reachable"][cond]))
        assert 0 <= u["success"]["ekf"] <= u["trials"]


def test_table1_on_the_arm_runs_other_episodes_than_the_free_camera(table1, table1_arm):
    """The same trials and noise (seed 0, gear, 5 per condition): the arm's lag, its Jacobian
    and its limits move every episode, so the scores differ from the free camera's."""
    free, arm = table1[2], table1_arm[2]
    assert free["world"] == "free" and "unreachable" not in free
    assert free["objects"] == arm["objects"] and free["seed"] == arm["seed"]
    for cond in ("normal", "adverse"):
        f, a = free["results"][cond]["ekf"], arm["results"][cond]["ekf"]
        assert f["n_trials"] == a["n_trials"] == 5
        assert (f["te_mean"], f["re_mean"], f["pearson_unc_mean"]) != (
            a["te_mean"], a["re_mean"], a["pearson_unc_mean"]
        )  # fmt: skip


def test_variant_suffix_names_every_option_and_the_world_last():
    assert table1_synthetic.variant_suffix() == ""
    assert table1_synthetic.variant_suffix(world="arm") == "_arm"
    assert table1_synthetic.variant_suffix(world="mjx") == "_mjx"
    assert (
        table1_synthetic.variant_suffix("taught", "isotropic", "edges", True, "arm")
        == "_taught_isotropic_edges_zoom_arm"
    )
    assert table1_synthetic.variant_suffix(refine="edges", refine_paths="wide") == "_edges_wide"
    assert table1_synthetic.variant_suffix(refine="none", refine_paths="wide") == ""


def test_a_preset_run_records_its_settings_and_merges_under_its_name():
    wide = table1_synthetic.refine_config("wide")
    assert wide["wide_path"] is True
    assert table1_synthetic.refine_config() != wide
    assert table1_synthetic.refine_config("three") == table1_synthetic.refine_config()


def test_unreachable_counts_the_trials_the_arm_misses_and_their_successes():
    reach = np.array([True, False, False, True, False, True])
    adverse = np.array([False, False, False, True, True, True])
    object_id = np.array([0, 0, 1, 0, 1, 1])
    scores = {"ekf": {"success": np.array([1, 1, 0, 1, 1, 0]),
                      "success_camera": np.array([1, 0, 0, 1, 1, 0])}}  # fmt: skip
    u = table1_synthetic.unreachable(scores, reach, object_id, adverse, ["a", "b"],
                                     ["normal", "adverse"])  # fmt: skip
    assert u["normal"] == {"trials": 2, "per_object": {"a": 1, "b": 1},
                           "success": {"ekf": 1}, "success_camera": {"ekf": 0}}  # fmt: skip
    assert u["adverse"]["trials"] == 1 and u["adverse"]["success"] == {"ekf": 1}
    ran = np.array([True, False, True, True, True, True])  # a shard's trials
    u = table1_synthetic.unreachable(scores, reach, object_id, adverse, ["a", "b"],
                                     ["normal"], ran)  # fmt: skip
    assert u["normal"]["trials"] == 1 and u["normal"]["success"] == {"ekf": 0}


def test_a_network_shard_from_main_merges_into_the_table(tmp_path):
    """The rendered loop through main: one part's shard (``--run-objects``), one method (each
    method's rendered episode is its own long compile, and programs with host callbacks are
    not kept by the persistent cache), merged by ``--merge`` into the quick table."""
    args = ["--detector", "network", "--refine", "none", "--quick", "--trials", "1", "--steps", "4"]
    args += ["--run-objects", "gear", "--methods", "ekf"]
    assert table1_synthetic.main([*args, "--out", str(tmp_path)]) == 0
    shard = tmp_path / "table1_network_gear.json"
    out = json.loads(shard.read_text())
    assert out["detector"].startswith("network")
    assert out["sizes"]["steps"] == 4 and out["sizes"]["trials_per_object_and_condition"] == 1
    assert out["run_objects"] == ["gear"] and set(out["weights_sha256"]) == {"gear"}
    assert list(out["methods"]) == ["ekf"]
    assert out["matmul_precision"] == "highest"  # full-precision products, the merge checks it
    for cond in ("normal", "adverse"):
        assert set(out["results"][cond]) == {"ekf"}
    merged_dir = tmp_path / "merged"
    assert table1_synthetic.main(["--merge", str(shard), "--out", str(merged_dir)]) == 0
    merged = json.loads((merged_dir / "table1_network.json").read_text())
    assert merged["results"] == out["results"]


# Shards of the network table: --run-objects and --merge


def _shard_files(tmp_path, split):
    """Shard JSON files with the keys ``main --run-objects`` writes, of one two-part table run
    with the synthetic detector per part (the network's path through ``evaluate``, but fast:
    main's shards need the network detector, whose one-method run is the test above)."""
    import jax

    from jaxvs import evaluation, servo

    objects, dets = (
        ["gear", "pipe"],
        {o: (evaluation.scene_detector, None) for o in ["gear", "pipe"]},
    )
    common = dict(experiment="table1_synthetic", seed=0, sizes={"steps": 150}, world="free",
                  paper=_common.PAPER_TABLE1, note="n",
                  methods={"ekf": {"gate": 0.99}, "pbvs": {"robust": "none"}})  # fmt: skip
    args = (jax.random.PRNGKey(0), objects, ["ekf", "pbvs"], ["normal", "adverse"], 2)
    kw = dict(cfg=servo.EpisodeConfig(steps=150), chunk=4, detectors=dets)
    paths = []
    for run in split:
        summary, scores, _, batch = evaluation.evaluate(*args, run_objects=run, **kw)
        summary.update(common, detector=f"net {run}", seconds=1.5)
        summary["per_trial"] = table1_synthetic._shard_scores(scores, batch, run, objects)
        path = tmp_path / f"shard_{'_'.join(run)}.json"
        path.write_text(json.dumps(summary))
        paths.append(str(path))
    whole = evaluation.evaluate(*args, **kw)[0]
    return paths, whole


def test_merged_shards_give_the_whole_tables_results(tmp_path):
    paths, whole = _shard_files(tmp_path, [["pipe"], ["gear"]])
    out = tmp_path / "merged"
    assert table1_synthetic.main(["--merge", *paths, "--out", str(out)]) == 0
    merged = json.loads((out / "table1_network.json").read_text())
    assert merged["results"] == json.loads(json.dumps(whole["results"]))
    assert merged["reachable"] == pytest.approx(whole["reachable"])
    assert [s["run_objects"] for s in merged["shards"]] == [["pipe"], ["gear"]]
    assert merged["seconds"] == 3.0 and (out / "table1_network_sr.png").exists()


def _one_method(path, method, out):
    """The shard at ``path`` as if it had run ``method`` alone (``--methods method``)."""
    sh = json.loads(pathlib.Path(path).read_text())
    sh["methods"] = {method: sh["methods"][method]}
    sh["per_trial"]["scores"] = {method: sh["per_trial"]["scores"][method]}
    sh["results"] = {c: {method: r[method]} for c, r in sh["results"].items()}
    out.write_text(json.dumps(sh))
    return str(out)


def test_shards_split_by_part_and_by_method_merge_into_the_whole_table(tmp_path):
    paths, whole = _shard_files(tmp_path, [["pipe"], ["gear"]])
    split = [_one_method(p, m, tmp_path / f"{i}_{m}.json")
             for i, p in enumerate(paths) for m in ("pbvs", "ekf")]  # fmt: skip
    merged = table1_synthetic.merge(split)
    assert json.loads(json.dumps(merged["results"])) == json.loads(json.dumps(whole["results"]))
    assert list(merged["methods"]) == ["pbvs", "ekf"]  # the table's order, not the shards'
    assert merged["reachable"] == pytest.approx(whole["reachable"])
    assert "mcnemar_vs_ekf" in merged["results"]["normal"]["pbvs"]
    with pytest.raises(ValueError, match="run pbvs on every object"):
        table1_synthetic.merge(split[1:])  # pipe's pbvs missing
    with pytest.raises(ValueError, match="run ekf on every object"):
        table1_synthetic.merge(split + split[1:2])  # pipe's ekf twice


def test_merge_refuses_shards_that_do_not_make_one_table(tmp_path):
    paths, _ = _shard_files(tmp_path, [["gear"]])
    with pytest.raises(ValueError, match="every object"):
        table1_synthetic.merge(paths)
    with pytest.raises(ValueError, match="every object"):
        table1_synthetic.merge(paths + paths)
    other = json.loads(pathlib.Path(paths[0]).read_text())
    other["methods"] = {"ekf": {"gate": None}}  # a shard of another version of the methods
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="ran ekf with other options"):
        table1_synthetic.merge([paths[0], str(tmp_path / "other.json")])
    other["methods"] = json.loads(pathlib.Path(paths[0]).read_text())["methods"]
    other["desired"] = "taught"  # a teach-by-showing table's shard
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="another table: desired"):
        table1_synthetic.merge([paths[0], str(tmp_path / "other.json")])
    del other["desired"]
    other["covariance"] = "isotropic"  # the network's keypoints with one covariance per frame
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="another table: covariance"):
        table1_synthetic.merge([paths[0], str(tmp_path / "other.json")])
    del other["covariance"]
    other["matmul_precision"] = "highest"  # a full-precision shard beside one made before
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="another table: matmul_precision 'default' != 'highest'"):
        table1_synthetic.merge([str(tmp_path / "other.json"), paths[0]])
    del other["matmul_precision"]
    other["covariance"] = "reported"  # what a shard without the key was made with
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="every object"):  # the covariances agree
        table1_synthetic.merge([paths[0], str(tmp_path / "other.json")])
    del other["covariance"]
    other["trials"] = 3
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="another table: trials"):
        table1_synthetic.merge([paths[0], str(tmp_path / "other.json")])
    other["trials"] = 2  # the shards' own again
    other["world"] = "arm"  # the same table on the Panda arm
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="another table: world 'free' != 'arm'"):
        table1_synthetic.merge([str(tmp_path / "other.json"), paths[0]])
    del other["world"]  # a shard written before --world: the free camera
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="every object"):  # the worlds agree
        table1_synthetic.merge([paths[0], str(tmp_path / "other.json")])
    # Refinement settings: a record without a field added since ran without what it adds.
    first = json.loads(pathlib.Path(paths[0]).read_text())
    first["refine_config"] = table1_synthetic.refine_config()
    (tmp_path / "first.json").write_text(json.dumps(first))
    other["refine_config"] = {k: v for k, v in first["refine_config"].items() if k != "wide_path"}
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="every object"):  # the settings agree
        table1_synthetic.merge([str(tmp_path / "first.json"), str(tmp_path / "other.json")])
    other["refine_config"]["wide_path"] = True
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="another table: refine_config"):
        table1_synthetic.merge([str(tmp_path / "first.json"), str(tmp_path / "other.json")])
    del other["refine_config"]
    other["trials"] = 3
    whole = tmp_path / "whole.json"
    whole.write_text(json.dumps({k: v for k, v in other.items() if k != "per_trial"}))
    with pytest.raises(ValueError, match="not a shard"):
        table1_synthetic.merge([str(whole)])


def test_shards_of_the_arm_merge_into_the_arms_table_with_its_unreachable_trials(tmp_path):
    """Shards run on an arm world (here relabelled: the trials' reachability is the arm's
    record, one trial marked unreachable) merge into ``table1_network_arm.json``, which counts
    the unreachable trials as one run would."""
    paths, whole = _shard_files(tmp_path, [["pipe"], ["gear"]])
    for i, path in enumerate(paths):
        sh = json.loads(pathlib.Path(path).read_text())
        sh["world"] = "arm"
        reach = [True] * len(sh["per_trial"]["trial_index"])
        reach[0] = i == 1  # pipe's first normal trial out of reach
        sh["per_trial"]["reachable"] = reach
        pathlib.Path(path).write_text(json.dumps(sh))
    out = tmp_path / "merged"
    assert table1_synthetic.main(["--merge", *paths, "--out", str(out)]) == 0
    assert not (out / "table1_network.json").exists()
    merged = json.loads((out / "table1_network_arm.json").read_text())
    assert merged["world"] == "arm"
    assert merged["results"] == json.loads(json.dumps(whole["results"]))
    u = merged["unreachable"]
    assert u["normal"]["trials"] == 1 and u["normal"]["per_object"] == {"gear": 0, "pipe": 1}
    assert u["adverse"]["trials"] == 0 and set(u["normal"]["success"]) == {"pbvs", "ekf"}
    pt = json.loads(pathlib.Path(paths[0]).read_text())["per_trial"]
    assert pt["object_id"][0] == 1 and not pt["adverse"][0]  # pipe's first normal trial
    for m in ("pbvs", "ekf"):
        assert u["normal"]["success"][m] == int(pt["scores"][m]["success"][0])


def _without_teach_ok(path, out):
    """A shard as written before the per-trial ``teach_ok`` score existed."""
    sh = json.loads(pathlib.Path(path).read_text())
    del sh["per_trial"]["dtypes"]["teach_ok"]
    for sc in sh["per_trial"]["scores"].values():
        del sc["teach_ok"]
    out.write_text(json.dumps(sh))
    return str(out)


def test_merge_refuses_a_shard_whose_trials_are_not_its_objects(tmp_path):
    paths, _ = _shard_files(tmp_path, [["gear"], ["pipe"]])
    # Shards written before teach_ok merge among themselves, not with newer ones.
    old = [_without_teach_ok(p, tmp_path / f"old{i}.json") for i, p in enumerate(paths)]
    merged = table1_synthetic.merge(old)
    assert "teach_failed" not in merged["results"]["normal"]["ekf"]
    assert table1_synthetic.merge(paths)["results"]["normal"]["ekf"]["teach_failed"] == 0
    with pytest.raises(ValueError, match="scores"):
        table1_synthetic.merge([old[0], paths[1]])
    bad = json.loads(pathlib.Path(paths[0]).read_text())
    bad["per_trial"]["trial_index"] = [i + 4 for i in bad["per_trial"]["trial_index"]]
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="bad.json: per_trial must hold the trials 0..3"):
        table1_synthetic.merge([str(tmp_path / "bad.json"), paths[1]])


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--quick", "--run-objects", "gear"], "--run-objects is for --detector network"),
        (["--detector", "network", "--quick", "--run-objects", "cat"], "must be distinct parts"),
        (["--detector", "network", "--quick", "--run-objects", "gear", "gear"], "distinct"),
        (["--merge", "a.json", "--run-objects", "gear"], "--merge takes shard files only"),
        (["--merge", "a.json", "--methods", "ekf"], "--merge takes shard files only"),
        (["--quick", "--methods", "ekf", "ekf"], "--methods must be distinct"),
        (["--quick", "--covariance", "isotropic"], "--covariance is for --detector network"),
        (["--merge", "a.json", "--world", "arm"], "--merge takes shard files only"),
        (["--quick", "--world", "moon"], "invalid choice: 'moon'"),
    ],
)
def test_shard_options_are_checked(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit):
        table1_synthetic.main([*argv, "--out", str(tmp_path)])
    assert message in capsys.readouterr().err


# Helpers


def test_chi2_quantile_matches_known_values():
    assert _common.chi2_quantile(0.95, 6) == pytest.approx(12.5916, abs=1e-4)
    assert _common.chi2_quantile(0.5, 2) == pytest.approx(2 * math.log(2), abs=1e-9)
    # a mean of 300 velocity NEES values is a chi-square of 1800 dof: no overflow there
    chi2 = pytest.importorskip("scipy.stats").chi2
    assert _common.chi2_quantile(0.025, 1800) == pytest.approx(chi2.ppf(0.025, 1800), rel=1e-12)
    x = [0.0, 1.0, 12.59, 1e3]
    np.testing.assert_allclose(_common.chi2_cdf(x, 6), chi2.cdf(x, 6), rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match="dof must be even"):
        _common.chi2_cdf(1.0, 3)


def test_box_clearance_is_zero_inside_and_the_gap_outside():
    centre = np.zeros((1, 3))
    half = np.full((1, 3), 0.01)
    C = np.eye(3)[None]
    valid = np.ones(1, bool)
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.05], [0.02, 0.02, 0.0]])
    d = _common.box_clearance(pts, centre, half, C, valid)
    np.testing.assert_allclose(d, [0.0, 0.04, math.sqrt(2) * 0.01], atol=1e-12)
    assert np.isinf(_common.box_clearance(pts, centre, half, C, ~valid)).all()


def test_the_side_by_side_table_gives_each_baseline_its_mcnemar_p_against_ekf(tmp_path):
    _, whole = _shard_files(tmp_path, [["gear", "pipe"]])
    rows = {
        (line.split()[0], line.split()[1]): line
        for line in table1_synthetic.format_side_by_side(whole).splitlines()[1:]
    }
    for cond in ("normal", "adverse"):
        test = whole["results"][cond]["pbvs"]["mcnemar_vs_ekf"]
        ours = rows[(cond, "PBVS")].split("|")[1]
        assert f"{test['success']['p']:.2g} / {test['success_camera']['p']:.2g}" in ours
        assert "/" not in rows[(cond, "EKF-PBVS")].split("|")[1].split("±")[-1]  # no p for itself
