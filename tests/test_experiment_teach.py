"""experiments/teach_by_showing.py: ``main(["--quick", "--out", tmp])`` runs the given and the
taught desired pose on Table I's trials and writes its JSON and figure."""

import pathlib
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from helpers import assert_picture  # noqa: E402

from experiments import teach_by_showing as tbs  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The quick run in a fresh interpreter: in a test worker that has already run many other
    programs, loading this experiment's episodes from the persistent compile cache can crash
    inside XLA's deserialiser (a segfault, not reproducible alone); a fresh process reads the
    same cache entries without it."""
    import json
    import os
    import subprocess

    out = tmp_path_factory.mktemp("teach_by_showing")
    code = (
        "import sys; from experiments import teach_by_showing as t; "
        f"sys.exit(t.main(['--quick', '--out', {str(out)!r}]))"
    )
    root = pathlib.Path(__file__).resolve().parents[1]
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, timeout=900)
    return proc.returncode, out, json.loads((out / "teach_by_showing.json").read_text())


def test_the_quick_run_covers_both_targets_for_its_methods_and_conditions(run):
    rc, out, d = run
    assert rc == 0
    assert d["methods"] == list(tbs.QUICK["methods"])
    assert list(d["results"]) == list(tbs.QUICK["stops"])
    for stop in d["results"].values():
        assert list(stop) == list(tbs.QUICK["detectors"])
        for det in stop.values():
            assert set(det) == set(tbs.DESIRED)
            for desired in det.values():
                for cond in ("normal", "adverse"):
                    for m in tbs.QUICK["methods"]:
                        e = desired[cond][m]
                        assert 0.0 <= e["sr"] <= 1.0 and e["n_trials"] == 5
                        assert e["whole_view"]["n_trials"] == d["whole_desired_view"][cond]
                        assert 0 <= e["teach_failed"] <= e["n_trials"]
    assert d["stops"]["tight"]["steps"] == 2 * d["sizes"]["steps"]
    assert_picture(out / "teach_by_showing.png")


def test_teaching_shrinks_the_final_error_under_a_persistent_bias(run):
    r = run[2]["results"]["tight"]["persistent_8px"]
    for m in tbs.QUICK["methods"]:
        given, taught = r["given"]["normal"][m], r["taught"]["normal"][m]
        assert taught["te_median_all"] < 0.5 * given["te_median_all"], m
