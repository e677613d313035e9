"""A user's CAD part, given as a path, is a part like the built-in ones in every command and API.

One convention: a part is a built-in name (any case) or the path of an STL/OBJ/PLY file, named by
the file's stem (:func:`jaxvs.objects.part`, :func:`jaxvs.objects.parts`), loaded with
``--units/--keypoints/--symmetric``. The part here is an L-bracket (legs 60 and 40 mm, 6 mm
thick, 30 mm deep) in millimetres. The command-line runs are tiny (2 trials, 40 steps, one method,
one condition) and share one compiled program (``--chunk 2``) through the suite's persistent
compile cache, which the subprocesses inherit (``$JAXVS_CACHE_DIR``, tests/conftest.py).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import types
import zlib
from pathlib import Path

import jax
import numpy as np
import pytest
import trimesh

os.environ.setdefault("MUJOCO_GL", "egl")

from helpers import refuse_to_serve  # noqa: E402

from jaxvs import cli, evaluation, objects  # noqa: E402
from keypoint_net import closed_loop, pipeline, render, scene, weights  # noqa: E402
from keypoint_net import data as kp_data  # noqa: E402

pytestmark = pytest.mark.slow

# fmt: off
RUN = ["--trials", "2", "--methods", "ekf", "--conditions", "normal", "--steps", "40",
       "--world", "free", "--chunk", "2", "--quiet", "--no-plots"]
# fmt: on


def _l_bracket() -> trimesh.Trimesh:
    """The L profile (legs 60 and 40 mm, 6 mm thick) extruded 30 mm, in millimetres; closed."""
    outline = np.array([[0, 0], [60, 0], [60, 6], [6, 6], [6, 40], [0, 40]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]])  # a fan inside the L
    return trimesh.creation.extrude_triangulation(outline, faces, 30.0)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("user_parts")
    mesh = _l_bracket()
    assert mesh.is_watertight
    mesh.export(d / "lbracket.stl")
    mesh.export(d / "gear.stl")  # a stem that is a built-in part's name
    (d / "other").mkdir()
    mesh.export(d / "other" / "lbracket.stl")  # another file of the same stem
    (d / "brackets").mkdir()  # a directory, not a file
    (d / "notes.txt").write_text("not a mesh")
    wide = _l_bracket()
    wide.apply_scale([1.2, 1.0, 1.0])
    wide.export(d / "wide.stl")  # another part
    return types.SimpleNamespace(
        dir=d,
        stl=d / "lbracket.stl",
        gear_stl=d / "gear.stl",
        other=d / "other" / "lbracket.stl",
        folder=d / "brackets",
        notes=d / "notes.txt",
        wide=d / "wide.stl",
    )


def _jaxvs(*args, cwd):
    """``jaxvs ARGS``: the installed console script beside this interpreter (``python -m
    jaxvs.cli`` where there is none, e.g. an uninstalled checkout), in ``cwd``, with this
    process's environment: the suite's compile cache included."""
    env = dict(os.environ)
    assert "JAXVS_CACHE_DIR" in env  # tests/conftest.py: the subprocess shares the suite's cache
    script = os.path.join(os.path.dirname(sys.executable), "jaxvs")
    command = [script] if os.path.isfile(script) else [sys.executable, "-m", "jaxvs.cli"]
    return subprocess.run(
        [*command, *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )


# ---------------------------------------------------------------------------------------------
# The resolver: objects.part, objects.parts, objects.is_path


def test_a_built_in_name_in_any_case_is_the_built_in_part():
    gear = objects.part("Gear")
    assert gear.name == "gear"
    np.testing.assert_array_equal(gear.keypoints, objects.get("gear").keypoints)


def test_a_path_is_the_file_loaded_with_the_options_and_named_by_its_stem(files):
    for spec in (str(files.stl), files.stl):  # a string or an os.PathLike
        part = objects.part(spec, units="mm")
        assert part.name == "lbracket"
        assert part.diameter == pytest.approx(np.sqrt(60**2 + 40**2 + 30**2) * 1e-3, rel=1e-6)
    four = objects.part(files.stl, units="mm", n_keypoints=4, symmetric=True)
    assert four.keypoints.shape == (5, 3) and four.symmetric
    via_user_part = objects.part(objects.UserPart(str(files.stl), units="mm", n_keypoints=4))
    np.testing.assert_array_equal(via_user_part.keypoints, four.keypoints)


def test_a_model_passes_through_as_it_is(files):
    model = objects.load(files.stl, units="mm")
    assert objects.part(model) is model
    assert objects.parts([model, "gear"])[0] is model


def test_options_are_refused_for_a_built_in_part():
    with pytest.raises(ValueError, match="units applies only to a part given as a CAD file"):
        objects.part("gear", units="mm")


def test_parts_mix_names_and_paths_and_the_options_apply_to_the_paths(files):
    gear, bracket = objects.parts(["gear", str(files.stl)], units="mm", n_keypoints=5)
    assert gear.name == "gear" and len(gear.keypoints) == 9  # the built-in part, as it is
    assert bracket.name == "lbracket" and len(bracket.keypoints) == 6
    assert bracket.diameter < 0.1  # read as millimetres


@pytest.mark.parametrize(
    "text, is_path",
    [
        ("gear", False),  # a built-in name, even where a file of that name exists
        ("GEAR", False),
        ("sprocket", False),  # neither: an unknown name
        ("bracket.STL", True),  # a mesh suffix, whether or not it exists
        ("part.ply", True),
        ("parts/bracket", True),  # a path separator
        ("notes.txt", True),  # exists (part then says what is wrong with it)
        ("brackets", True),
    ],
)
def test_which_strings_are_paths(files, monkeypatch, text, is_path):
    monkeypatch.chdir(files.dir)
    (files.dir / "gear").write_text("")
    assert objects.is_path(text) is is_path
    assert objects.is_path(Path("gear")) is True  # an os.PathLike always is


def test_a_file_named_like_a_built_in_part_must_be_renamed(files):
    with pytest.raises(ValueError, match=r"named 'gear'.*copy or rename.*my_gear\.stl"):
        objects.part(files.gear_stl)
    with pytest.raises(ValueError, match=r"^parts: .*named 'gear'.*my_gear\.stl"):
        objects.parts(["pipe", files.gear_stl])


def test_two_files_of_one_stem_are_refused_naming_the_rename(files):
    with pytest.raises(ValueError, match=r"^parts: .*other.*named 'lbracket'.*my_lbracket\.stl"):
        objects.parts([files.stl, files.other])
    model = objects.load(files.stl, units="mm")  # a model of that name, and the file
    with pytest.raises(ValueError, match=r"as the part 'lbracket' is.*my_lbracket\.stl"):
        objects.parts([model, files.other])
    with pytest.raises(ValueError, match=r"^parts must not repeat a name"):
        objects.parts([files.stl, str(files.stl)])  # the same file twice


def test_a_directory_missing_file_other_format_or_unknown_name_say_so(files):
    with pytest.raises(IsADirectoryError, match="is a directory, not a mesh file"):
        objects.part(files.folder)
    with pytest.raises(FileNotFoundError, match="mesh file not found"):
        objects.part(files.dir / "nope.stl")
    with pytest.raises(ValueError, match="unsupported mesh format '.txt'"):
        objects.part(files.notes)
    with pytest.raises(ValueError, match=r"unknown object 'sprocket': choose from .*STL/OBJ/PLY"):
        objects.part("sprocket")
    with pytest.raises(FileNotFoundError, match=r"^--objects: mesh file not found"):
        objects.parts(["gear", "nope.stl"], what="--objects")


# ---------------------------------------------------------------------------------------------
# evaluation: a part's name keys its trials


def test_a_parts_trials_are_keyed_by_its_name_and_the_built_in_parts_trials_do_not_move(files):
    key = jax.random.PRNGKey(4)
    mixed = evaluation.make_batch(key, ["gear", objects.UserPart(str(files.stl), "mm")],
                                  ["normal"], 2)  # fmt: skip
    alone = evaluation.make_batch(key, ["gear"], ["normal"], 2)
    for a, b in zip(jax.tree.leaves(mixed), jax.tree.leaves(alone), strict=True):
        np.testing.assert_array_equal(a[:2], b)  # gear's rows: bit for bit
    np.testing.assert_array_equal(mixed.trial_id[2:, 0], zlib.crc32(b"lbracket"))
    model = objects.load(files.stl, units="mm")
    np.testing.assert_array_equal(mixed.X_o[2], np.asarray(model.keypoints, np.float32))
    as_model = evaluation.make_batch(key, ["gear", model], ["normal"], 2)
    for a, b in zip(jax.tree.leaves(mixed), jax.tree.leaves(as_model), strict=True):
        np.testing.assert_array_equal(a, b)


def test_parts_of_one_evaluation_need_the_same_keypoint_count(files):
    five = objects.UserPart(str(files.stl), "mm", n_keypoints=5)
    with pytest.raises(ValueError, match=r"^object_names: .*same number of keypoints"):
        evaluation.make_batch(jax.random.PRNGKey(0), ["gear", five], ["normal"], 1)


# ---------------------------------------------------------------------------------------------
# jaxvs evaluate --objects gear,./lbracket.stl


@pytest.fixture(scope="module")
def runs(files):
    """``jaxvs evaluate`` of gear with the bracket, and of gear alone, on the same seed."""
    mixed = _jaxvs("evaluate", "--objects", "gear,./lbracket.stl", "--units", "mm", *RUN,
                   "--out", "mixed", cwd=files.dir)  # fmt: skip
    alone = _jaxvs("evaluate", "--objects", "gear", *RUN, "--out", "alone", cwd=files.dir)
    for r in (mixed, alone):
        assert r.returncode == 0, r.stderr[-3000:]
    return types.SimpleNamespace(
        mixed=mixed,
        alone=alone,
        summary=json.loads((files.dir / "mixed" / "summary.json").read_text()),
        gear_only=json.loads((files.dir / "alone" / "summary.json").read_text()),
    )


def test_evaluate_reports_the_users_part_by_its_stem(runs, files):
    lines = runs.mixed.stdout.splitlines()
    at = lines.index("  per-object SR %: gear, lbracket")
    assert lines[at + 1].split()[0] == "ekf" and len(lines[at + 1].split()) == 3  # two cells
    s = runs.summary
    assert s["objects"] == ["gear", "lbracket"]
    entry = s["results"]["normal"]["ekf"]
    assert entry["n_trials"] == 4
    assert entry["per_object"]["lbracket"]["n_trials"] == 2
    assert s["user_parts"] == {
        "lbracket": {"path": str(files.stl.resolve()), "units": "mm", "n_keypoints": 8,
                     "symmetric": False},
    }  # fmt: skip
    assert "user_parts" not in runs.gear_only  # a built-in evaluation's summary has none


def test_evaluate_runs_the_gears_trials_whatever_part_comes_with_it(runs):
    with_part = runs.summary["results"]["normal"]["ekf"]["per_object"]["gear"]
    gear_only = runs.gear_only["results"]["normal"]["ekf"]
    assert with_part == gear_only["per_object"]["gear"]  # pearson_unc_mean: per-trial figures
    assert with_part["pearson_unc_mean"] is not None


def _evaluate_error(capsys, objects_arg, *extra):
    rc = cli.main(["evaluate", "--objects", objects_arg, *RUN, *extra, "--out", "unused"])
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and err.startswith("error: "), err
    return err


def test_evaluate_refuses_a_stem_that_is_a_built_in_name_naming_the_rename(files, capsys):
    err = _evaluate_error(capsys, f"pipe,{files.gear_stl}")
    assert "named 'gear'" in err and str(files.dir / "my_gear.stl") in err


def test_evaluate_refuses_a_directory_a_missing_file_and_an_unknown_name(files, capsys):
    assert "is a directory" in _evaluate_error(capsys, f"gear,{files.folder}")
    assert "mesh file not found" in _evaluate_error(capsys, f"gear,{files.dir / 'nope.stl'}")
    assert "unknown object 'sprocket'" in _evaluate_error(capsys, "gear,sprocket")
    err = _evaluate_error(capsys, f"{files.stl},{files.other}")
    assert "my_lbracket.stl" in err


def test_evaluate_refuses_a_symmetric_part_it_would_score_by_add(files, capsys):
    err = _evaluate_error(capsys, f"gear,{files.stl}", "--units", "mm", "--symmetric")
    assert "--symmetric" in err and "ADD-S" in err


def test_evaluate_refuses_part_options_without_a_path_and_unequal_keypoint_counts(files, capsys):
    assert "--units applies only to your own parts" in _evaluate_error(
        capsys, "gear", "--units", "mm"
    )
    err = _evaluate_error(capsys, f"gear,{files.stl}", "--units", "mm", "--keypoints", "5")
    assert "same number of keypoints" in err


def test_evaluate_network_needs_the_users_weights_and_says_how_to_make_them(
    files, capsys, monkeypatch
):
    monkeypatch.chdir(files.dir)
    err = _evaluate_error(capsys, "gear,lbracket.stl", "--units", "mm", "--detector", "network",
                          "--refine", "none")  # fmt: skip
    assert f"no keypoint weights for part 'lbracket': {files.dir / 'lbracket.npz'}" in err
    assert f"jaxvs train-keypoints --object {files.stl.resolve()} --units mm" in err


# ---------------------------------------------------------------------------------------------
# The rendered closed loop of a user's part


def _weights_for(model, path: Path, part: objects.UserPart) -> Path:
    """Weights for ``model`` as train-keypoints would record them (the gear's network inside:
    what it detects does not matter here)."""
    w = weights.load("gear")
    info = {**w.info, "object": model.name, "mesh": part.path, "mesh_options": part.options(),
            "keypoints": np.asarray(model.keypoints).tolist()}  # fmt: skip
    return weights.save(path, w.params, w.model_cfg, w.vote_cfg, w.cov_scale, w.K, w.image_size,
                        info)  # fmt: skip


def test_network_detectors_of_a_user_part_read_its_weights_and_render_its_mesh(files, tmp_path):
    part = objects.UserPart(str(files.stl), "mm").resolved()
    model = part.load("lbracket")
    path = _weights_for(model, tmp_path / "lbracket.npz", part)
    dets, K = closed_loop.detectors(["gear", part], weights={"lbracket": path})
    np.testing.assert_allclose(K, closed_loop.controller_K(weights.load("gear").K))
    factory, (_, _, edge_model) = dets["lbracket"]
    assert factory.name == "lbracket" and factory.part == part and edge_model is None
    assert dets["gear"][0].part is None
    other = objects.UserPart(str(files.stl), "mm", n_keypoints=7)  # not the trained keypoints
    with pytest.raises(ValueError, match="the weights detect 9 keypoints but part 'lbracket'"):
        closed_loop.detectors([other], weights={"lbracket": path})
    cfg = render.RenderConfig(height=48, width=64)
    T = np.array([[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.25], [0, 0, 0, 1]], float)  # above
    params = scene.SceneParams(np.zeros((2, 3)), np.full((2, 3), 0.01), np.tile(np.eye(3), (2, 1, 1)),
                               np.zeros(2, bool), np.array([0.3, 0.3, 0.0]), False, 1)  # fmt: skip
    try:
        img = closed_loop.render_batch("lbracket", cfg, T[None], np.array([0]), [params],
                                       part=factory.part)[0]  # fmt: skip
        gear = closed_loop.render_batch("gear", cfg, T[None], np.array([0]), [params])[0]
    finally:
        closed_loop.close_pools()
    s = scene.ServoScene(model, cfg)
    try:
        want = s.render(T, 0, params)
    finally:
        s.close()
    np.testing.assert_array_equal(img, want)
    assert not np.array_equal(img, gear)


def test_network_detectors_of_a_user_part_without_weights_say_which_file_and_command(
    files, monkeypatch
):
    monkeypatch.chdir(files.dir)
    with pytest.raises(weights.WeightsNotFoundError) as err:
        closed_loop.detectors([objects.UserPart("lbracket.stl", "mm", 6)])
    msg = str(err.value)
    assert f"{files.dir / 'lbracket.npz'} not found" in msg
    want = f"jaxvs train-keypoints --object {files.stl.resolve()} --units mm --keypoints 6"
    assert want in msg


# ---------------------------------------------------------------------------------------------
# The keypoint commands and the server


def test_eval_keypoints_without_weights_is_one_error_line(files):
    r = _jaxvs("eval-keypoints", "--object", "./lbracket.stl", cwd=files.dir)
    assert r.returncode == 2, r.stderr[-3000:]
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-3000:]
    assert lines[0].startswith(
        f"error: no keypoint weights for part 'lbracket': {files.dir / 'lbracket.npz'} not found"
    )
    assert "jaxvs train-keypoints --object ./lbracket.stl" in lines[0]


def test_eval_keypoints_checks_the_given_file_against_the_weights(files, tmp_path, capsys):
    part = objects.UserPart(str(files.stl), "mm").resolved()
    path = _weights_for(part.load("lbracket"), tmp_path / "lbracket.npz", part)
    with pytest.raises(SystemExit) as err:  # the weights were made for another file's part
        cli.main(["eval-keypoints", "--object", "lbracket", "--mesh", str(files.wide),
                  "--weights", str(path)])  # fmt: skip
    assert err.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: the keypoints of part 'lbracket'") and err.count("\n") == 1


@pytest.mark.parametrize("command", ["train-keypoints", "render-keypoints"])
def test_train_and_render_keypoints_take_the_part_as_a_path(files, monkeypatch, command):
    seen = {}
    monkeypatch.setattr(pipeline, "train_object", lambda name, **kw: seen.update(kw, name=name))
    monkeypatch.setattr(kp_data, "generate", lambda out, name, *a, **kw: seen.update(kw, name=name))
    extra = ["--out", str(files.dir / "renders")] if command == "render-keypoints" else []
    rc = cli.main([command, "--object", str(files.stl), "--units", "mm", "--symmetric", *extra])
    assert rc == 0
    assert seen["name"] == "lbracket"
    assert seen["mesh"] == objects.UserPart(str(files.stl), "mm", symmetric=True)
    if command == "train-keypoints":
        assert seen["weights_path"] == "lbracket.npz"  # ./NAME.npz, as with --mesh


def test_keypoint_commands_refuse_the_file_given_twice_or_a_stem_clash(files, capsys):
    for argv in (
        ["train-keypoints", "--object", str(files.stl), "--mesh", str(files.stl)],
        ["train-keypoints", "--object", str(files.gear_stl)],
        ["eval-keypoints", "--object", str(files.folder)],
    ):
        with pytest.raises(SystemExit) as err:
            cli.main(argv)
        assert err.value.code == 2
        assert capsys.readouterr().err.count("error: ") == 1


def test_train_keypoints_from_missing_weights_is_one_error_line(files, capsys, monkeypatch):
    monkeypatch.setattr(pipeline, "train_object", lambda *a, **kw: pytest.fail("trained"))
    missing = files.dir / "old" / "lbracket.npz"
    with pytest.raises(SystemExit) as err:
        cli.main(["train-keypoints", "--object", str(files.stl), "--units", "mm",
                  "--init-from", str(missing)])  # fmt: skip
    assert err.value.code == 2
    line = capsys.readouterr().err.strip()
    assert line.startswith(f"error: --init-from: no keypoint weights at {missing}")
    assert "jaxvs train-keypoints --object" in line and "\n" not in line


def test_serve_takes_the_part_as_a_path(files, monkeypatch, capsys):
    seen = refuse_to_serve(monkeypatch)
    monkeypatch.chdir(files.dir)
    rc = cli.main(["serve", "--object", "./lbracket.stl", "--units", "mm", "--quiet"])
    assert rc == 2 and "not started" in capsys.readouterr().err
    assert seen["cfg"].object == "lbracket"
    assert seen["cfg"].mesh == objects.UserPart(str(files.stl), "mm").resolved()
    rc = cli.main(["serve", "--object", str(files.gear_stl), "--quiet"])
    assert rc == 2 and "my_gear.stl" in capsys.readouterr().err


def test_serve_refuses_a_users_mesh_under_a_built_in_name(tmp_path, capsys):
    """``jaxvs serve --object gear --mesh bracket.stl`` would load the shipped gear weights for
    another part: one error line naming --object, exit status 2, before any server starts."""
    from jaxvs import cli

    rc = cli.main(["serve", "--object", "gear", "--mesh", str(tmp_path / "bracket.stl")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: --object gear is a built-in part") and "my_gear" in err
