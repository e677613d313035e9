"""Provenance of the committed network Table I: each committed table is what its committed shards
merge to, every shard ran at full precision with the refinement settings and the weights that
ship, and the tracker baseline's shards hold the edge table's trials. A result that no longer
matches the files it names is reported here, not found in a reader's hands.

Run as ``python -m experiments.check_committed [--results DIR]`` (default
``experiments/results/table1_synthetic``): one line per problem on stderr and exit status 1, or
``ok`` and 0. This checks data, not code, so it is not part of the test suite; ``.ci/run`` runs it
after the tests.

What a failure asks for: a retrained part's shipped weights need its shard re-run
(``benchmarks/gpu_session.sh table1-shard PART``); a change to the rendered loop's refinement
settings (``keypoint_net.closed_loop.REFINE_CFG``) or to a part's weights needs the edge shards
re-run (``benchmarks/gpu_session.sh table1-parallel``); then the tables merged again
(``python -m experiments.table1_synthetic --merge SHARDS``).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from experiments import _common, table1_synthetic

RESULTS = pathlib.Path(__file__).resolve().parent / "results" / "table1_synthetic"
METHODS = ("ibvs", "pbvs", "ekf")
EDGE_TRIALS = 30


def _read(path: pathlib.Path) -> dict:
    return json.loads(path.read_text())


def _committed(results: pathlib.Path, name: str) -> tuple[dict | None, list[str]]:
    """The committed table ``name`` under ``results`` (``None`` and a problem where missing)."""
    path = results / name
    return (_read(path), []) if path.is_file() else (None, [f"{name} is missing"])


def _merged(paths, label: str, problems: list[str]) -> dict | None:
    """:func:`table1_synthetic.merge` of ``paths`` as its JSON file holds it, or ``None`` with
    the merge's refusal added to ``problems`` (``label`` names the folder)."""
    try:
        return json.loads(json.dumps(table1_synthetic.merge([str(p) for p in paths])))
    except ValueError as err:
        problems.append(f"{label} do not merge: {err}")
        return None


def _weights(shard: dict, label: str) -> list[str]:
    return [
        f"{label}: {part}'s weights changed since the shard ran (sha256 {sha[:12]}...)"
        for part, sha in shard["weights_sha256"].items()
        if sha != _common.weights_sha256(part)
    ]


def check_network_table(results: pathlib.Path) -> list[str]:
    """``table1_network.json`` against ``shards/table1_network_PART.json``: one shard per part,
    the table their merge, every shard at full precision with the weights that ship."""
    shards = sorted((results / "shards").glob("table1_network_*.json"))
    if not shards:
        return ["shards/ holds no shard"]
    names = {p.stem.removeprefix("table1_network_") for p in shards}
    problems = []
    if names != set(_common.OBJECTS):
        problems.append(
            f"shards/: the shards' parts {sorted(names)} are not {sorted(_common.OBJECTS)}"
        )
    committed, missing = _committed(results, "table1_network.json")
    problems += missing
    merged = _merged(shards, "shards/", problems)
    if committed is not None and merged is not None:
        for key in ("results", "reachable"):
            if merged[key] != committed[key]:
                problems.append(f"table1_network.json: {key} are not the merge of shards/")
        runs = [sorted(s["run_objects"][0] for s in t["shards"]) for t in (merged, committed)]
        if runs[0] != runs[1]:
            problems.append(f"table1_network.json: shards {runs[1]}, shards/ hold {runs[0]}")
    if committed is not None and committed.get("matmul_precision") != "highest":
        problems.append("table1_network.json: not at full precision (matmul_precision)")
    for path in shards:
        shard = _read(path)
        if shard.get("matmul_precision") != "highest":
            problems.append(f"shards/{path.name}: not at full precision (matmul_precision)")
        problems += _weights(shard, f"shards/{path.name}")
    return problems


def check_edge_table(results: pathlib.Path) -> tuple[list[str], dict[str, list[dict]]]:
    """``table1_network_edges.json`` against ``edges_shards/PART_METHOD/``: the table their
    merge, one shard per part and method, each of :data:`EDGE_TRIALS` trials with the
    refinement settings and the weights that ship. Also returns the shards read, by folder."""
    shards = sorted((results / "edges_shards").glob("*/table1_network_edges_*.json"))
    if not shards:
        return ["edges_shards/ holds no shard"], {}
    committed, problems = _committed(results, "table1_network_edges.json")
    merged = _merged(shards, "edges_shards/", problems)
    if committed is not None and merged is not None:
        if not merged["refine"] == committed["refine"] == "edges":
            problems.append(
                f"table1_network_edges.json: refine {committed['refine']!r} (its shards': "
                f"{merged['refine']!r}); both must be 'edges'"
            )
        if merged["results"] != committed["results"]:
            problems.append("table1_network_edges.json: results are not the merge of edges_shards/")
        runs = sorted((s["run_objects"][0], *s["methods"]) for s in merged["shards"])
        want = sorted((o, m) for o in _common.OBJECTS for m in METHODS)
        if runs != want:
            problems.append(f"edges_shards/: runs {runs}, not one per part and method {want}")
    by_folder: dict[str, list[dict]] = {}
    for path in shards:
        shard, label = _read(path), f"edges_shards/{path.parent.name}"
        if table1_synthetic.shard_refine_config(shard) != table1_synthetic.refine_config():
            problems.append(f"{label}: refinement settings are not table1_synthetic's")
        if shard["trials"] != EDGE_TRIALS:
            problems.append(f"{label}: {shard['trials']} trials, not {EDGE_TRIALS}")
        problems += _weights(shard, label)
        by_folder.setdefault(path.parent.name, []).append(shard)
    return problems, by_folder


def check_tracker_baseline(results: pathlib.Path, edges: dict[str, list[dict]]) -> list[str]:
    """``mbt_shards/PART_mbt/``: MBT-PBVS is compared with EKF-PBVS trial by trial, so each
    shard holds the trials of the edge table's ``PART_ekf`` shard (``edges``: the edge shards
    by folder) and ran the same refinement settings, the ones that ship."""
    shards = sorted((results / "mbt_shards").glob("*/table1_network_edges_*.json"))
    if not shards:
        return ["mbt_shards/ holds no shard"]
    problems = []
    for path in shards:
        shard, label = _read(path), f"mbt_shards/{path.parent.name}"
        part = shard["run_objects"][0]
        ekf = edges.get(f"{part}_ekf", [])
        if len(ekf) != 1:
            problems.append(f"{label}: {len(ekf)} shards in edges_shards/{part}_ekf, not one")
            continue
        (reference,) = ekf
        settings = table1_synthetic.shard_refine_config
        if not settings(shard) == settings(reference) == table1_synthetic.refine_config():
            problems.append(f"{label}: refinement settings are not those of the edge table")
        if shard["per_trial"]["trial_index"] != reference["per_trial"]["trial_index"]:
            problems.append(f"{label}: its trials are not those of {part}'s EKF-PBVS edge shard")
        if list(shard["per_trial"]["scores"]) != ["mbt"]:
            problems.append(f"{label}: scores {list(shard['per_trial']['scores'])}, not ['mbt']")
    return problems


def problems(results: pathlib.Path = RESULTS) -> list[str]:
    """Every problem found in the committed results under ``results``, one line each."""
    edge_problems, edges = check_edge_table(results)
    return [
        *check_network_table(results),
        *edge_problems,
        *check_tracker_baseline(results, edges),
    ]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", type=pathlib.Path, default=RESULTS, help="(default: %(default)s)")
    found = problems(p.parse_args(argv).results)
    for line in found:
        print(f"check_committed: {line}", file=sys.stderr)
    if found:
        return 1
    print("ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
