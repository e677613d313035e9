"""Specification of keypoint_net.weights, the shipped weights and the command line."""

from __future__ import annotations

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from jaxvs import objects  # noqa: E402
from keypoint_net import cli, model, render, voting, weights  # noqa: E402


@pytest.fixture(scope="module")
def gear():
    return weights.load("gear")


@pytest.fixture(scope="module")
def detect(gear):
    return jax.jit(
        lambda x, k: voting.detect(gear.params, x, k, gear.model_cfg, gear.vote_cfg, gear.cov_scale)
    )


def test_every_default_part_has_shipped_weights_and_a_manifest_entry():
    man = weights.manifest()
    for name in objects.names():
        assert weights.resolve(name).stat().st_size < 8e6  # a few MB
        entry = man[name]
        assert entry["file"] == f"{name}.npz" and entry["steps"] > 0
        assert "normal" in entry["metrics"] and "occluded" in entry["metrics"]


def test_shipped_weights_find_keypoints_on_a_fresh_render(gear, detect):
    """On renders never used for training (seed 987654, no occluders), the median keypoint error
    is within the loose bound ``max(10 px, 2 x the manifest's measured median error)``: the
    shipped file, loading and detection reproduce what ``eval-keypoints`` recorded."""
    recorded = weights.manifest()["gear"]["metrics"]["normal"]["kp_err_median_px"]
    bound = max(10.0, 2.0 * recorded)
    h, w = gear.image_size
    cfg = render.RenderConfig(height=h, width=w)
    errors = []
    with render.Renderer("gear", cfg) as r:
        for i in range(4):
            s = r.sample(987654, i, occlude=False)
            kp = detect(jnp.asarray(s.rgb), jax.random.PRNGKey(i))
            ok = np.asarray(kp.ok)
            assert bool(kp.detected) and ok.sum() >= 4
            errors.append(np.median(np.linalg.norm(np.asarray(kp.uv) - s.keypoints, axis=-1)[ok]))
    assert np.median(errors) < bound, (errors, bound)


def test_detect_gives_finite_outputs_on_a_blank_image(gear, detect):
    h, w = gear.image_size
    kp = detect(jnp.zeros((h, w, 3), jnp.uint8), jax.random.PRNGKey(0))
    for a in (kp.uv, kp.cov):
        assert np.all(np.isfinite(np.asarray(a)))


@pytest.mark.parametrize(
    "image, match",
    [
        (np.zeros((64, 64), np.uint8), "shape"),
        (np.zeros((64, 64, 4), np.uint8), "shape"),
        (np.zeros((60, 64, 3), np.uint8), "multiples of 16"),
        (np.zeros((64, 64, 3), np.int32), "dtype"),
    ],
)
def test_bad_images_are_value_errors_naming_the_image(image, match):
    with pytest.raises(ValueError, match=match) as err:
        model.check_image(image)
    assert "image" in str(err.value)


def test_bad_image_is_refused_before_running_the_network(gear):
    with pytest.raises(ValueError, match="image"):
        voting.detect(gear.params, np.zeros((64, 64), np.uint8), jax.random.PRNGKey(0))


def test_missing_weights_file_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="weights not found") as err:
        weights.load(tmp_path / "nope.npz")
    assert isinstance(err.value, FileNotFoundError)
    with pytest.raises(FileNotFoundError, match="train-keypoints"):
        weights.load("no_such_part")


def test_not_a_weights_file_is_a_value_error(tmp_path):
    path = tmp_path / "bad.npz"
    np.savez(path, x=np.zeros(3))
    with pytest.raises(ValueError, match="not a keypoint_net weights file"):
        weights.load(path)


def test_save_and_load_round_trip(tmp_path, gear):
    path = weights.save(tmp_path / "w.npz", gear.params, gear.model_cfg, gear.vote_cfg, 2.5,
                        gear.K, gear.image_size, {"object": "gear"})  # fmt: skip
    back = weights.load(path)
    assert back.cov_scale == 2.5 and back.model_cfg == gear.model_cfg
    a = jax.tree_util.tree_leaves(gear.params)
    b = jax.tree_util.tree_leaves(back.params)
    assert all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(a, b, strict=True))


def test_cli_registers_the_keypoint_commands():
    parser = argparse.ArgumentParser()
    cli.add_commands(parser.add_subparsers(dest="cmd"))
    args = parser.parse_args(["train-keypoints", "--object", "gear", "--steps", "5"])
    assert args.steps == 5 and callable(args.func)
    args = parser.parse_args(["eval-keypoints", "--object", "gear"])
    assert callable(args.func)
    args = parser.parse_args(["train-keypoints", "--object", "my_part"])
    with pytest.raises(SystemExit, match="--mesh"):  # a user's part needs its CAD file
        args.func(args)


def test_train_keypoints_takes_a_clock_budget_and_refuses_a_non_positive_one():
    parser = argparse.ArgumentParser()
    cli.add_commands(parser.add_subparsers(dest="cmd"))
    args = parser.parse_args(["train-keypoints", "--object", "gear", "--seconds", "600"])
    assert args.seconds == 600.0 and args.steps is None
    args = parser.parse_args(["train-keypoints", "--object", "gear", "--seconds", "0"])
    with pytest.raises(SystemExit, match="--seconds must be > 0"):
        args.func(args)


def test_install_copies_a_runs_weights_and_records_them_in_the_manifest(tmp_path, gear):
    import json

    from keypoint_net import train_all

    run = tmp_path / "run"
    info = {**gear.info, "steps": 1234, "device": "gpu:Some GPU", "train_seconds": 99.0}
    info.update(init_from=None, steps_total=1234)  # a fresh run, whatever the shipped file was
    weights.save(run / "gear.npz", gear.params, gear.model_cfg, gear.vote_cfg, 1.7, gear.K,
                 gear.image_size, info)  # fmt: skip
    cond = {"n_images": 150, "add_01d": 0.5, "proj2d_5px": 0.25, "kp_err_px": 3.0,
            "kp_err_median_px": 2.0, "coverage95": 0.95, "detect_rate": 1.0}  # fmt: skip
    metrics = {"eval_seed": 20000, "count": 150, "normal": cond, "occluded": cond}
    args = {"batch": 32, "crop": [128, 160], "out": "x", "workers": 3, "progress": True}
    summary = {"args": {**args, "dtype": "bfloat16", "steps": None},
               "gear": {"metrics": metrics, "info": info}}  # fmt: skip
    (run / "summary_gear.json").write_text(json.dumps(summary))
    shipped = tmp_path / "shipped"
    rows = train_all.install(run, directory=shipped)
    assert (shipped / "gear.npz").read_bytes() == (run / "gear.npz").read_bytes()
    entry = weights.manifest(shipped)["gear"]
    assert entry["steps"] == 1234 and entry["device"] == "gpu:Some GPU"
    assert entry["metrics"] == metrics and entry["cov_scale"] == pytest.approx(1.7)
    assert entry["command"] == (
        "python -m keypoint_net.train_all --objects gear --batch 32 --crop 128 160 --dtype bfloat16"
    )
    assert rows[0].startswith("| gear | 1234 (Some GPU) | normal (150) | 50.0 % | 25.0 %")
    with pytest.raises(FileNotFoundError, match="cat"):
        train_all.install(run, ["cat"], directory=shipped)


def test_a_users_mesh_may_not_take_a_built_in_parts_name(capsys, tmp_path):
    """``--object gear --mesh bracket.stl`` would train into (or evaluate with) the shipped gear
    weights: refused with one error line, exit status 2, nothing written."""
    parser = argparse.ArgumentParser()
    cli.add_commands(parser.add_subparsers(dest="cmd"))
    mesh = tmp_path / "bracket.stl"
    for cmd in ("train-keypoints", "eval-keypoints"):
        args = parser.parse_args([cmd, "--object", "gear", "--mesh", str(mesh)])
        with pytest.raises(SystemExit) as exc:
            args.func(args)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("error: --object gear is a built-in part")
        assert "--object my_gear" in err
    assert list(tmp_path.iterdir()) == []
