"""Specification of training further from a weights file (``init_params`` / ``init_from``)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import types

import jax
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from keypoint_net import data, model, pipeline, render, train, train_all, weights  # noqa: E402

pytestmark = pytest.mark.slow

TINY = model.ModelConfig(widths=(8, 8, 16, 16, 16))
OTHER = model.ModelConfig(widths=(8, 8, 16, 16, 24))
CFG = render.RenderConfig(height=32, width=48, distance=(0.12, 0.2))
TC = train.TrainConfig(steps=3, batch_size=2, lr=3e-3, warmup=1, log_every=1, ckpt_every=10**9)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("kp") / "ds"
    data.generate(out, "gear", 2, 0, CFG, shard_size=2, workers=0, progress=False)
    return data.load(out)


def _fit(name, root, init_from=None, model_cfg=TINY, steps=2, tag="a"):
    """``pipeline.train_object`` at toy size into ``root``; returns the weights file."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JAXVS_CACHE_DIR", str(root / "cache"))
        return pipeline.train_object(
            name, count=2, render_cfg=CFG, model_cfg=model_cfg, calib_count=2,
            train_cfg=dataclasses.replace(TC, steps=steps), workers=0, progress=False,
            out=root / f"run_{name}_{tag}", weights_path=root / f"{name}_{tag}.npz",
            init_from=init_from,
        )  # fmt: skip


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """gear trained 2 steps from scratch, then 3 more from that file."""
    root = tmp_path_factory.mktemp("chain")
    first = _fit("gear", root)
    second = _fit("gear", root, init_from=first, model_cfg=model.ModelConfig(), steps=3, tag="b")
    return types.SimpleNamespace(root=root, first=first, second=second)


def test_init_params_are_the_starting_point(tiny_dataset, tmp_path):
    start = model.init(jax.random.PRNGKey(7), TINY, (32, 48))
    params, history = train.train(tiny_dataset, tmp_path, dataclasses.replace(TC, steps=0), TINY,
                                  progress=False, init_params=start)  # fmt: skip
    assert history == []
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(start), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_training_from_init_params_starts_at_step_one_with_the_warm_up(tiny_dataset, tmp_path):
    start = model.init(jax.random.PRNGKey(7), TINY, (32, 48))
    _, history = train.train(tiny_dataset, tmp_path, TC, TINY, progress=False, init_params=start)
    assert [row[0] for row in history] == [1, 2, 3]
    assert history[0][4] == pytest.approx(train.learning_rate(TC, 0))


def test_a_checkpoint_wins_over_init_params(tiny_dataset, tmp_path):
    train.train(tiny_dataset, tmp_path, dataclasses.replace(TC, steps=2), TINY, progress=False)
    start = model.init(jax.random.PRNGKey(7), TINY, (32, 48))
    _, history = train.train(tiny_dataset, tmp_path, TC, TINY, progress=False, init_params=start)
    assert [row[0] for row in history] == [3]


def test_init_params_of_another_architecture_are_a_value_error(tiny_dataset, tmp_path):
    other = model.init(jax.random.PRNGKey(0), OTHER, (32, 48))
    with pytest.raises(ValueError, match=r"init_params\S* has shape"):
        train.train(tiny_dataset, tmp_path, TC, TINY, progress=False, init_params=other)


def test_init_params_of_another_tree_are_a_value_error(tiny_dataset, tmp_path):
    with pytest.raises(ValueError, match="init_params is not a parameter tree"):
        train.train(tiny_dataset, tmp_path, TC, TINY, progress=False, init_params={"w": 1.0})


def test_the_continued_file_keeps_the_architecture_of_the_one_it_started_from(chain):
    w = weights.load(chain.second)
    assert (w.model_cfg.widths, w.model_cfg.context) == (TINY.widths, TINY.context)


def test_the_continued_file_records_its_start_and_the_total_steps(chain):
    info = weights.load(chain.second).info
    assert info["steps"] == 3 and info["steps_total"] == 5
    sha = hashlib.sha256(chain.first.read_bytes()).hexdigest()[:16]
    assert info["init_from"]["file"] == chain.first.name
    assert info["init_from"]["sha256"] == sha
    assert info["init_from"]["steps_total"] == 2


def test_a_file_trained_from_scratch_counts_only_its_own_steps(chain):
    info = weights.load(chain.first).info
    assert info["steps_total"] == info["steps"] == 2 and "init_from" not in info


def test_continuing_from_another_parts_file_is_a_value_error_before_rendering(chain, tmp_path):
    with pytest.raises(ValueError, match="holds weights of part 'gear', not 'pipe'"):
        _fit("pipe", tmp_path, init_from=chain.first, tag="x")
    assert not (tmp_path / "cache").exists()


def test_continuing_with_another_architecture_is_a_value_error_before_rendering(chain, tmp_path):
    with pytest.raises(ValueError, match="leave model_cfg's architecture at its default"):
        _fit("gear", tmp_path, init_from=chain.first, model_cfg=OTHER, tag="y")
    assert not (tmp_path / "cache").exists()


def test_train_all_names_missing_init_files_before_rendering(tmp_path, capsys):
    with pytest.raises(SystemExit):
        train_all.main(["--out", str(tmp_path / "o"), "--objects", "gear",
                        "--init-from", str(tmp_path)])  # fmt: skip
    assert "no gear.npz in" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


METRICS = {"n_images": 2, "add_01d": 0.5, "proj2d_5px": 0.5, "kp_err_px": 3.0,
           "kp_err_median_px": 2.0, "coverage95": 0.95, "detect_rate": 1.0}  # fmt: skip


def _run_folder(d, path, args):
    """A ``train_all --out`` folder holding ``path`` as gear.npz and its summary entry."""
    d.mkdir()
    (d / "gear.npz").write_bytes(path.read_bytes())
    info = weights.load(path).info
    rec = {"metrics": {"normal": METRICS, "occluded": METRICS}, "info": info}
    (d / "summary.json").write_text(json.dumps({"args": args, "gear": rec}))
    return d


def test_install_ships_the_file_and_records_the_chain_in_the_manifest(chain, tmp_path):
    src = _run_folder(tmp_path / "run", chain.second, {"batch": 2, "init_from": "shipped"})
    rows = train_all.install(src, directory=tmp_path / "shipped")
    entry = weights.manifest(tmp_path / "shipped")["gear"]
    assert (tmp_path / "shipped" / "gear.npz").read_bytes() == chain.second.read_bytes()
    assert entry["steps"] == 3 and entry["steps_total"] == 5
    assert entry["init_from"]["file"] == chain.first.name
    assert "--init-from shipped" in entry["command"]
    assert rows[0].startswith(f"| gear | 5 (3 from {chain.first.name})")


def test_install_of_a_file_from_scratch_clears_an_earlier_init_record(chain, tmp_path):
    shipped = tmp_path / "shipped"
    train_all.install(_run_folder(tmp_path / "a", chain.second, {}), directory=shipped)
    train_all.install(_run_folder(tmp_path / "b", chain.first, {}), directory=shipped)
    entry = weights.manifest(shipped)["gear"]
    assert entry["init_from"] is None and entry["steps_total"] == entry["steps"] == 2


def test_install_names_a_part_without_files(tmp_path):
    (tmp_path / "summary.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="no weights file and summary entry for 'cat'"):
        train_all.install(tmp_path, ["cat"], directory=tmp_path / "shipped")
