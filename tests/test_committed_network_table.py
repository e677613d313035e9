"""The committed network Table I (``experiments/results/table1_synthetic/table1_network.json``) is
what its committed shards merge to, at full precision, with the weights that ship: a result that
no longer matches the files it names fails here, not in a reader's hands."""

import json
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments import _common, table1_synthetic  # noqa: E402

RESULTS = ROOT / "experiments" / "results" / "table1_synthetic"
SHARDS = sorted((RESULTS / "shards").glob("table1_network_*.json"))


@pytest.fixture(scope="module")
def committed():
    return json.loads((RESULTS / "table1_network.json").read_text())


def test_the_shards_cover_every_part_once():
    names = {p.stem.removeprefix("table1_network_") for p in SHARDS}
    assert names == {"zigzag", "pipe", "gear", "cat", "connector"}


def test_the_committed_table_is_the_merge_of_the_committed_shards(committed):
    merged = json.loads(json.dumps(table1_synthetic.merge([str(p) for p in SHARDS])))
    assert merged["results"] == committed["results"]
    assert merged["reachable"] == committed["reachable"]
    assert sorted(s["run_objects"][0] for s in merged["shards"]) == sorted(
        s["run_objects"][0] for s in committed["shards"]
    )


def test_every_shard_ran_at_full_precision(committed):
    assert committed["matmul_precision"] == "highest"
    for path in SHARDS:
        assert json.loads(path.read_text())["matmul_precision"] == "highest", path.name


@pytest.mark.parametrize("path", SHARDS, ids=lambda p: p.stem)
def test_each_shard_names_the_weights_that_ship(path):
    """A retrained part's shipped file needs its shard re-run (benchmarks/gpu_session.sh
    table1-shard PART) before the table may speak for it."""
    shard = json.loads(path.read_text())
    for part, sha in shard["weights_sha256"].items():
        assert sha == _common.weights_sha256(part), f"{path.name}: {part}'s weights changed"


EDGE_SHARDS = sorted((RESULTS / "edges_shards").glob("*/table1_network_edges_*.json"))


def test_the_committed_edge_refined_table_is_the_merge_of_its_shards():
    committed = json.loads((RESULTS / "table1_network_edges.json").read_text())
    merged = json.loads(json.dumps(table1_synthetic.merge([str(p) for p in EDGE_SHARDS])))
    assert merged["refine"] == committed["refine"] == "edges"
    assert merged["results"] == committed["results"]
    runs = sorted((s["run_objects"][0], *s["methods"]) for s in merged["shards"])
    assert runs == sorted((o, m) for o in _common.OBJECTS for m in ("ibvs", "pbvs", "ekf"))


@pytest.mark.parametrize("path", EDGE_SHARDS, ids=lambda p: p.parent.name)
def test_each_edge_refined_shard_ran_the_refinement_and_weights_that_ship(path):
    """A change to the rendered loop's refinement settings (keypoint_net.closed_loop.REFINE_CFG)
    or to a part's weights needs the shards re-run (benchmarks/gpu_session.sh table1-parallel)
    before the table may speak for the code."""
    shard = json.loads(path.read_text())
    assert table1_synthetic.shard_refine_config(shard) == table1_synthetic.refine_config(), (
        path.parent.name
    )
    assert shard["trials"] == 30
    for part, sha in shard["weights_sha256"].items():
        assert sha == _common.weights_sha256(part), f"{path.parent.name}: {part}'s weights changed"


MBT_SHARDS = sorted((RESULTS / "mbt_shards").glob("*/table1_network_edges_*.json"))


@pytest.mark.parametrize("path", MBT_SHARDS, ids=lambda p: p.parent.name)
def test_the_tracker_baseline_shards_share_the_edge_tables_trials_and_settings(path):
    """MBT-PBVS (gear and zigzag) is compared with EKF-PBVS trial by trial: its shards must hold
    the same trials as the edge table's and ran the same refinement settings."""
    shard = json.loads(path.read_text())
    part = shard["run_objects"][0]
    (ekf,) = [p for p in EDGE_SHARDS if p.parent.name == f"{part}_ekf"]
    ekf = json.loads(ekf.read_text())
    settings = table1_synthetic.shard_refine_config
    assert settings(shard) == settings(ekf) == table1_synthetic.refine_config()
    assert shard["per_trial"]["trial_index"] == ekf["per_trial"]["trial_index"]
    assert list(shard["per_trial"]["scores"]) == ["mbt"]
