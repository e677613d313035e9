"""Specification of keypoint_net.render and keypoint_net.data (MuJoCo EGL renders, datasets)."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from jaxvs import objects  # noqa: E402
from keypoint_net import data, render  # noqa: E402

CFG = render.RenderConfig(height=64, width=80)


@pytest.fixture(scope="module")
def renderer():
    r = render.Renderer("gear", CFG)
    yield r
    r.close()


def test_render_is_deterministic_per_seed(renderer):
    a, b = renderer.sample(3, 7), renderer.sample(3, 7)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.mask, b.mask)
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    c = renderer.sample(4, 7)
    assert not np.array_equal(a.T_co, c.T_co)


def test_sample_shapes_and_dtypes(renderer):
    s = renderer.sample(0, 0)
    assert s.rgb.shape == (64, 80, 3) and s.rgb.dtype == np.uint8
    assert s.mask.shape == (64, 80) and s.mask.dtype == bool
    assert s.keypoints.shape == (9, 2) and s.T_co.shape == (4, 4)


def test_unoccluded_mask_matches_projected_mesh(renderer):
    """Every projected mesh vertex inside the image lands on (or next to) the part's mask."""
    import cv2

    obj = objects.get("gear")
    v = np.asarray(obj.mesh.vertices)
    for i in range(3):
        s = renderer.sample(11, i, occlude=False)
        if s.occlusion > 0.01:  # a distractor in front: skip this one
            continue
        p = v @ s.T_co[:3, :3].T + s.T_co[:3, 3]
        uv = np.stack([renderer.K[0, 0] * p[:, 0] / p[:, 2] + renderer.K[0, 2],
                       renderer.K[1, 1] * p[:, 1] / p[:, 2] + renderer.K[1, 2]], -1)  # fmt: skip
        px = np.round(uv).astype(int)
        inside = (px[:, 0] >= 0) & (px[:, 0] < 80) & (px[:, 1] >= 0) & (px[:, 1] < 64)
        grown = cv2.dilate(s.mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        assert np.mean(grown[px[inside, 1], px[inside, 0]]) > 0.98
        # and the mask is no larger than the projected silhouette's bounding box
        ys, xs = np.nonzero(s.mask)
        assert xs.min() >= px[inside, 0].min() - 2 and xs.max() <= px[inside, 0].max() + 2


def test_part_centre_in_view_at_workspace_depth(renderer):
    c = np.asarray(objects.get("gear").keypoints[-1])
    for i in range(5):
        s = renderer.sample(5, i)
        depth = (s.T_co[:3, :3] @ c + s.T_co[:3, 3])[2]
        assert 0.1 - 1e-9 <= depth <= 0.45 + 1e-9
        u, v = s.keypoints[-1]
        assert 0 <= u < 80 and 0 <= v < 64


def test_occluders_hide_at_most_half(renderer):
    occ = [renderer.sample(2, i, occlude=True).occlusion for i in range(4)]
    assert max(occ) <= 0.5 + 1e-9 and max(occ) > 0.0


def test_dataset_shards_resume_to_the_same_data(tmp_path):
    out = tmp_path / "ds"
    data.generate(out, "gear", 4, 1, CFG, shard_size=2, workers=0, progress=False)
    first = data.load(out)
    (out / "shard_00001.npz").unlink()
    data.generate(out, "gear", 4, 1, CFG, shard_size=2, workers=0, progress=False)
    again = data.load(out)
    np.testing.assert_array_equal(first.rgb, again.rgb)
    assert len(again) == 4 and again.keypoints.shape == (4, 9, 2)


def test_dataset_with_other_settings_is_refused(tmp_path):
    out = tmp_path / "ds"
    data.generate(out, "gear", 2, 1, CFG, shard_size=2, workers=0, progress=False)
    with pytest.raises(ValueError, match="other settings"):
        data.generate(out, "gear", 2, 2, CFG, shard_size=2, workers=0, progress=False)


def test_missing_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="meta.json"):
        data.load(tmp_path / "nothing")


def test_a_users_cad_part_renders_from_its_mesh_file(tmp_path):
    stl = objects.get("gear").write_mesh(tmp_path, "stl")
    out = tmp_path / "ds"
    data.generate(out, "my_gear", 2, 0, CFG, shard_size=2, workers=0, progress=False, mesh=stl)
    ds = data.load(out)
    assert ds.meta["object"] == "my_gear" and ds.meta["mesh"] == str(stl)
    assert ds.mask.any(axis=(1, 2)).all() and ds.keypoints.shape == (2, 9, 2)


def test_render_config_from_its_json_record_is_the_same_config():
    cfg = render.RenderConfig(height=120, width=160, distance=(0.2, 0.3), augment=False)
    record = json.loads(json.dumps(dataclasses.asdict(cfg)))  # distance becomes a list
    assert render.RenderConfig.from_dict(record) == cfg


def test_renders_when_mujoco_was_imported_before_the_renderer_without_a_display():
    """MuJoCo takes its OpenGL backend from MUJOCO_GL at its first import; a program that
    imported it first (``jaxvs.edges.model``, ``jaxvs.worlds``) without the variable and without
    a display still renders (EGL, the renderer's default)."""
    import subprocess
    import sys

    code = (
        "import mujoco\n"
        "from keypoint_net import render\n"
        "with render.Renderer('gear', render.RenderConfig(height=48, width=64)) as r:\n"
        "    s = r.sample(0, 0)\n"
        "print(s.rgb.shape, int(s.rgb.max()) > 0)\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("(48, 64, 3) True")
