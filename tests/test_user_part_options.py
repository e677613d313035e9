"""A user's CAD part with load options (units, keypoint count, symmetry), end to end.

``jaxvs.objects.UserPart`` carries the options from the command line (``--units``, ``--keypoints``,
``--symmetric`` next to ``--mesh``) and the Python API (``mesh=UserPart(...)``) into the renders,
the dataset cache, the training, the weights file, the detector and the servo server. Tiny sizes
throughout: a few renders of 32 x 48 pixels, a network of width 4 that takes no step.
"""

from __future__ import annotations

import argparse
import json
import shutil
import types

import numpy as np
import pytest
import trimesh
from helpers import refuse_to_serve

import keypoint_net
from jaxvs import bridge, cli, objects
from keypoint_net import cli as kp_cli
from keypoint_net import data, evaluate, model, pipeline, render, scene, train, weights

# keypoint_net.render sets MUJOCO_GL=egl (unless set) on import, before MuJoCo is imported.

CFG = render.RenderConfig(height=32, width=48, augment=False)
TINY = model.ModelConfig(widths=(4, 4, 4, 4, 4), context=())
MM = dict(units="mm", n_keypoints=5, symmetric=True)  # the options under test


def _l_plate(scale: float) -> trimesh.Trimesh:
    """An L-shaped plate 50 x 30 x 8 mm (no symmetry: FPS has no ties), in units of ``scale`` m."""
    outline = np.array([[0, 0], [50, 0], [50, 12], [14, 12], [14, 30], [0, 30]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]])
    k = 1e-3 / scale
    return trimesh.creation.extrude_triangulation(outline * k, faces, 8.0 * k)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("parts")
    mm, m = d / "plate_mm.stl", d / "plate_m.stl"
    _l_plate(1e-3).export(mm)
    _l_plate(1.0).export(m)
    return types.SimpleNamespace(dir=d, mm=str(mm), m=str(m))


@pytest.fixture(scope="module")
def trained(files, tmp_path_factory):
    """``pipeline.train_object`` for the plate in millimetres with 5 keypoints, symmetric."""
    root = tmp_path_factory.mktemp("train")
    part = objects.UserPart(files.mm, **MM)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JAXVS_CACHE_DIR", str(root / "cache"))
        path = pipeline.train_object(
            "plate", mesh=part, count=2, render_cfg=CFG, model_cfg=TINY, calib_count=2,
            train_cfg=train.TrainConfig(steps=0, batch_size=2), workers=0, progress=False,
            out=root / "run", weights_path=root / "plate.npz",
        )  # fmt: skip
    return types.SimpleNamespace(path=path, part=part, w=weights.load(path))


def test_units_mm_scales_the_model_to_metres(files):
    in_mm = objects.UserPart(files.mm, units="mm").load("plate")
    in_m = objects.load(files.m, name="plate", units="m")
    assert in_mm.diameter == pytest.approx(in_m.diameter, rel=1e-6)  # STL stores float32
    assert 0.05 < in_mm.diameter < 0.07  # metres: the 50 x 30 x 8 mm plate
    np.testing.assert_allclose(in_mm.keypoints, in_m.keypoints, atol=1e-7)


def test_a_plain_mesh_path_means_the_default_load_options(files):
    assert objects.user_part(files.m) == objects.UserPart(files.m, "auto", 8, False)
    assert data.Spec("out", "plate", 1, 0, mesh=files.m).mesh == objects.UserPart(files.m)
    np.testing.assert_array_equal(
        data.part("plate", files.m).keypoints, objects.load(files.m, name="plate").keypoints
    )


def test_a_user_part_round_trips_through_json_and_hashes_by_value(files):
    part = objects.UserPart(files.mm, **MM)
    back = objects.user_part(json.loads(json.dumps(part.to_json())))
    assert back == part and hash(back) == hash(part)


@pytest.mark.parametrize(
    "options, match",
    [({"units": "cm"}, "units"), ({"n_keypoints": 0}, "n_keypoints"),
     ({"n_keypoints": 2.5}, "n_keypoints"), ({"symmetric": "yes"}, "symmetric")],
)  # fmt: skip
def test_bad_load_options_are_refused_by_name(files, options, match):
    with pytest.raises(ValueError, match=match):
        objects.UserPart(files.mm, **options)


def test_keypoint_count_reaches_the_dataset(files, tmp_path):
    part = objects.UserPart(files.mm, **MM)
    data.generate(tmp_path / "ds", "plate", 2, 0, CFG, shard_size=2, workers=0, progress=False,
                  mesh=part)  # fmt: skip
    ds = data.load(tmp_path / "ds")
    assert ds.keypoints.shape == (2, MM["n_keypoints"] + 1, 2)
    assert ds.meta["mesh"] == files.mm and ds.meta["mesh_options"] == MM
    assert data.mesh_of(ds.meta) == part


def test_changing_an_option_changes_the_cache_key(files):
    base = objects.UserPart(files.mm, units="mm")
    variants = [base, objects.UserPart(files.mm, units="auto"),
                objects.UserPart(files.mm, units="mm", n_keypoints=5),
                objects.UserPart(files.mm, units="mm", symmetric=True),
                objects.UserPart(files.m, units="mm")]  # fmt: skip
    outs = {str(pipeline.spec("plate", 0, 4, CFG, mesh=v).out) for v in variants}
    assert len(outs) == len(variants)


def test_changing_the_mesh_files_content_changes_the_cache_key(files, tmp_path):
    path = tmp_path / "part.stl"
    shutil.copy(files.mm, path)
    before = pipeline.spec("plate", 0, 4, CFG, mesh=path).out
    _l_plate(0.5e-3).export(path)  # the same file, re-exported at twice the size
    assert pipeline.spec("plate", 0, 4, CFG, mesh=path).out != before


def test_the_same_part_however_its_path_is_written_shares_a_cache_key(files, monkeypatch):
    monkeypatch.chdir(files.dir)
    relative = pipeline.spec("plate", 0, 4, CFG, mesh=objects.UserPart("plate_mm.stl", **MM))
    absolute = pipeline.spec("plate", 0, 4, CFG, mesh=objects.UserPart(files.mm, **MM))
    assert relative.out == absolute.out and relative.mesh == absolute.mesh


def test_builtin_cache_keys_are_unchanged():
    assert pipeline.spec("gear", 0, 4, CFG, root="r").out.name == "gear_s0_n4_32x48_mix"


def test_a_dataset_folder_rendered_with_other_options_is_refused(files, tmp_path):
    out = tmp_path / "ds"
    data.generate(out, "plate", 1, 0, CFG, workers=0, progress=False, mesh=files.m)
    data.generate(out, "plate", 1, 0, CFG, workers=0, progress=False, mesh=files.m)  # reused
    other = objects.UserPart(files.m, n_keypoints=5)
    with pytest.raises(ValueError, match="other settings"):
        data.generate(out, "plate", 1, 0, CFG, workers=0, progress=False, mesh=other)


def test_a_dataset_recorded_without_options_was_made_with_the_defaults(files, tmp_path):
    out = tmp_path / "ds"
    data.generate(out, "plate", 1, 0, CFG, workers=0, progress=False, mesh=files.m)
    meta = json.loads((out / "meta.json").read_text())
    del meta["mesh_options"]  # a dataset whose record has no load options
    (out / "meta.json").write_text(json.dumps(meta))
    data.generate(out, "plate", 1, 0, CFG, workers=0, progress=False, mesh=files.m)
    assert data.mesh_of(data.load(out).meta) == objects.UserPart(files.m)
    with pytest.raises(ValueError, match="other settings"):
        data.generate(out, "plate", 1, 0, CFG, workers=0, progress=False,
                      mesh=objects.UserPart(files.m, units="m"))  # fmt: skip


@pytest.mark.slow
def test_keypoint_count_reaches_the_weights(trained):
    n = MM["n_keypoints"] + 1
    assert trained.w.model_cfg.n_keypoints == n
    assert np.asarray(trained.w.info["keypoints"]).shape == (n, 3)
    assert trained.w.info["mesh"] == trained.part.resolved().path
    assert trained.w.info["mesh_options"] == MM


def test_weights_saved_for_a_user_part_reload_the_same_keypoints(trained):
    obj = weights.object_model(trained.w)
    want = trained.part.load("plate")
    assert obj.name == "plate" and obj.symmetric
    np.testing.assert_array_equal(obj.keypoints, want.keypoints)
    np.testing.assert_allclose(obj.keypoints, trained.w.info["keypoints"], atol=1e-12)


def test_weights_whose_mesh_file_changed_since_training_are_refused(trained, tmp_path):
    path = tmp_path / "plate.stl"
    shutil.copy(trained.part.path, path)
    info = {**trained.w.info, "mesh": str(path)}
    w = trained.w
    moved = weights.save(tmp_path / "w.npz", w.params, w.model_cfg, w.vote_cfg, w.cov_scale, w.K,
                         w.image_size, info)  # fmt: skip
    weights.object_model(weights.load(moved))  # the same file: accepted
    _l_plate(0.5e-3).export(path)
    with pytest.raises(ValueError, match="differ from those the weights were trained on"):
        weights.object_model(weights.load(moved))


def test_training_with_a_data_folder_of_other_options_is_refused(files, tmp_path):
    out = tmp_path / "ds"
    data.generate(out, "plate", 1, 0, CFG, workers=0, progress=False, mesh=files.m)
    with pytest.raises(ValueError, match="holds renders of"):
        pipeline.train_object("plate", data_dir=out, mesh=objects.UserPart(files.m, n_keypoints=5))


def test_a_detector_for_other_keypoints_is_refused(trained):
    default = objects.UserPart(trained.part.path, units="mm")  # 8 keypoints, not 5
    with pytest.raises(ValueError, match="detect 6 keypoints but"):
        keypoint_net.load_detector("plate", weights=trained.path, mesh=default)
    with pytest.raises(bridge.ImageDetectorUnavailable, match="keypoints"):
        bridge.load_image_detector("plate", str(trained.path), default)


@pytest.mark.slow
def test_symmetric_reaches_the_metrics_as_add_s(files):
    """A box, seen from ``T_seen`` while the truth is ``T_seen @ Rz(pi)`` (a half-turn that maps
    the box onto itself): the PnP pose, ``T_seen``, is a miss by ADD and a hit by ADD-S, the
    metric of a part loaded with ``symmetric=True``."""
    box = trimesh.creation.box(extents=(0.04, 0.03, 0.02))
    path = files.dir / "box.stl"
    box.export(path)
    K = render.camera_matrix(CFG)
    T_seen = np.eye(4)
    T_seen[:3, 3] = [0.0, 0.0, 0.25]
    half_turn = np.diag([-1.0, -1.0, 1.0, 1.0])  # about the object's z axis: a box symmetry
    T_true = (T_seen @ half_turn)[None]
    scores = {}
    for symmetric in (False, True):
        obj = objects.UserPart(str(path), units="m", symmetric=symmetric).load("box")
        X = np.asarray(obj.keypoints)
        p = X @ T_seen[:3, :3].T + T_seen[:3, 3]
        uv = (p[:, :2] / p[:, 2:]) * K[0, 0] + K[:2, 2]
        n = len(X)
        kps = types.SimpleNamespace(uv=uv[None], cov=np.tile(np.eye(2), (1, n, 1, 1)),
                                    ok=np.ones((1, n), bool))  # fmt: skip
        scores[symmetric] = evaluate.pose_metrics(kps, T_true, obj, K)
    assert scores[False]["add_metric"] == "add" and scores[False]["add_01d"] == 0.0
    assert scores[True]["add_metric"] == "add-s" and scores[True]["add_01d"] == 1.0


def test_renderer_places_all_five_distractor_parts_of_a_user_scene(files):
    import mujoco

    part = objects.UserPart(files.m, units="m").load("plate")
    for cls, prefix in ((render.Renderer, "kp_mesh"), (scene.ServoScene, "sv_mesh")):
        with cls(part, CFG) as r:
            names = [mujoco.mj_id2name(r.m, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(r.m.nbody)]
            bodies = [i for i, n in enumerate(names) if n.startswith(prefix)]
            assert len(bodies) == len(objects.names()) == 5
            assert sorted(r.mesh_mocap) == sorted(int(r.m.body_mocapid[b]) for b in bodies)


def _parser():
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="cmd")
    kp_cli.add_commands(sub)
    return parser


@pytest.mark.parametrize("command", ["train-keypoints", "render-keypoints"])
@pytest.mark.parametrize("flags", [["--units", "mm"], ["--keypoints", "12"], ["--symmetric"]])
def test_part_flags_without_mesh_are_refused_by_the_keypoint_commands(command, flags):
    extra = ["--out", "x"] if command == "render-keypoints" else []
    args = _parser().parse_args([command, "--object", "gear", *extra, *flags])
    with pytest.raises(SystemExit, match=f"{flags[0]} applies only .*--mesh PATH"):
        args.func(args)


def test_part_flags_without_mesh_are_refused_by_serve(capsys):
    rc = cli.main(["serve", "--object", "gear", "--keypoints", "12", "--symmetric", "--quiet"])
    assert rc == 2
    assert "--keypoints and --symmetric apply only" in capsys.readouterr().err


def test_a_keypoint_count_below_one_is_refused_on_the_command_line(files):
    args = _parser().parse_args(["train-keypoints", "--object", "p", "--mesh", files.mm,
                                 "--keypoints", "0"])  # fmt: skip
    with pytest.raises(SystemExit, match="--keypoints must be >= 1"):
        args.func(args)


def test_part_flags_reach_train_object(files, monkeypatch):
    seen = {}
    monkeypatch.setattr(pipeline, "train_object", lambda name, **kw: seen.update(kw) or "w.npz")
    args = _parser().parse_args(["train-keypoints", "--object", "plate", "--mesh", files.mm,
                                 "--units", "mm", "--keypoints", "5", "--symmetric"])  # fmt: skip
    assert args.func(args) == 0
    assert seen["mesh"] == objects.UserPart(files.mm, **MM)


def test_part_flags_reach_the_servers_model(files, monkeypatch, capsys):
    seen = refuse_to_serve(monkeypatch)
    monkeypatch.chdir(files.dir)
    rc = cli.main(["serve", "--object", "plate", "--mesh", "plate_mm.stl", "--units", "mm",
                   "--keypoints", "5", "--symmetric", "--quiet"])  # fmt: skip
    assert rc == 2 and "not started" in capsys.readouterr().err
    assert seen["cfg"].mesh == objects.UserPart(files.mm, **MM).resolved()  # an absolute path
    with pytest.raises(bridge.ProtocolError, match="min_keypoints"):  # 6 keypoints, not 9
        bridge.parse_configure({"type": "configure", "min_keypoints": 7}, seen["cfg"])


@pytest.mark.slow
def test_eval_of_weights_for_a_symmetric_user_part_scores_add_s(trained, tmp_path, monkeypatch):
    monkeypatch.setenv("JAXVS_CACHE_DIR", str(tmp_path))
    res = pipeline.eval_object("plate", trained.path, count=1, workers=0, progress=False)
    assert res["normal"]["add_metric"] == res["occluded"]["add_metric"] == "add-s"


@pytest.mark.slow
def test_eval_reports_add_per_depth_bin_over_every_image(trained, tmp_path, monkeypatch):
    monkeypatch.setenv("JAXVS_CACHE_DIR", str(tmp_path))
    res = pipeline.eval_object("plate", trained.path, count=2, workers=0, progress=False)
    for cond in ("normal", "occluded"):
        bins = res[cond]["add_01d_by_distance"]
        assert bins["edges_m"] == list(evaluate.DISTANCE_BINS)
        assert sum(bins["count"]) == res[cond]["n_images"] == 2
        row = bins["add_01d"]
        assert len(row) == len(bins["count"])
        assert all(x is None or 0.0 <= x <= 1.0 for x in row)
        assert [x is None for x in row] == [n == 0 for n in bins["count"]]
