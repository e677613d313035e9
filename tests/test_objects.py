"""Tests for jaxvs.objects: the five built-in parts, their keypoints and MJCF, and loading CAD."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist, pdist

from jaxvs import objects

NAMES = objects.names()
SYMMETRY_TOL = 1.5e-3  # m: a transform within this of the surface everywhere is a symmetry


@pytest.fixture(scope="module", params=NAMES)
def obj(request):
    return objects.get(request.param)


def _distance_to_surface(mesh, points):
    """Exact distance from each point to the nearest triangle (brute force over the faces)."""
    a, b, c = (mesh.triangles[None, :, i] for i in range(3))
    p = np.asarray(points)[:, None, :]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    height = np.sum((p - a) * n, axis=-1)
    q = p - height[..., None] * n  # projection onto each triangle's plane
    inside = np.ones(height.shape, dtype=bool)
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= np.sum(np.cross(v - u, q - u) * n, axis=-1) >= 0
    edge = []
    for u, v in ((a, b), (b, c), (c, a)):
        t = np.clip(np.sum((p - u) * (v - u), -1) / np.sum((v - u) ** 2, -1), 0, 1)
        edge.append(np.linalg.norm(p - (u + t[..., None] * (v - u)), axis=-1))
    return np.where(inside, np.abs(height), np.min(edge, axis=0)).min(axis=1)


# --- symmetry detection --------------------------------------------------------------------------


def _rotation(axis, angle):
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _candidate_symmetries(mesh):
    """Rotations (proper) and rotoreflections (improper) that a symmetric part would have.

    Any symmetry axis or mirror-plane normal of a rigid body is a principal axis of inertia
    through its centre of mass; where two principal moments (nearly) coincide the principal axes in
    their plane are arbitrary, so two-fold axes and mirror normals are sampled in that plane too.
    """
    axes = mesh.principal_inertia_vectors
    moments = mesh.principal_inertia_components
    proper, improper = [], []
    for a in axes:
        mirror = np.eye(3) - 2 * np.outer(a, a)
        for n in range(1, 13):
            for k in range(n):
                R = _rotation(a, 2 * np.pi * k / n)
                if k:
                    proper.append(R)
                improper.append(R @ mirror)
    for i in range(3):
        for j in range(i + 1, 3):
            if abs(moments[i] - moments[j]) < 0.05 * moments.max():
                for phi in np.radians(np.arange(0, 180, 5)):
                    a = np.cos(phi) * axes[i] + np.sin(phi) * axes[j]
                    proper.append(_rotation(a, np.pi))
                    improper.append(np.eye(3) - 2 * np.outer(a, a))
    return mesh.center_mass, proper, improper


def _surface_misfit(mesh, transforms, centre):
    """For each transform: the largest distance from a moved surface sample to the surface samples.

    Distances beyond ``2 * SYMMETRY_TOL`` come back as ``inf`` (the tree stops looking).
    """
    points, _ = trimesh.sample.sample_surface(mesh, 1000, seed=1)
    reference, _ = trimesh.sample.sample_surface(mesh, 20000, seed=2)
    moved = np.einsum("tij,nj->tni", np.asarray(transforms), points - centre) + centre
    d, _ = cKDTree(reference).query(moved.reshape(-1, 3), distance_upper_bound=2 * SYMMETRY_TOL)
    return d.reshape(len(transforms), -1).max(axis=1)


def _maps_onto_itself(points, centre, R, tol=1e-3):
    moved = (points - centre) @ R.T + centre
    d = cdist(moved, points)
    nearest = d.argmin(axis=1)
    return bool(np.all(d.min(axis=1) < tol) and len(set(nearest)) == len(points))


def test_surface_distance_helper_is_exact():
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    points = [[0.0, 0.0, 0.0], [0.5, 0.2, 1.0], [3.0, 0.0, 0.0], [2.0, 2.0, 2.0]]
    np.testing.assert_allclose(_distance_to_surface(box, points), [1.0, 0.0, 2.0, np.sqrt(3)])


def test_symmetry_detector_finds_the_symmetries_of_a_box_and_a_prism():
    box = trimesh.creation.box(extents=(0.04, 0.03, 0.02))
    prism = trimesh.creation.cylinder(radius=0.02, height=0.01, sections=12)
    for mesh in (box, prism):
        centre, proper, improper = _candidate_symmetries(mesh)
        assert _surface_misfit(mesh, proper, centre).min() < SYMMETRY_TOL
        assert _surface_misfit(mesh, improper, centre).min() < SYMMETRY_TOL
    assert _maps_onto_itself(box.vertices, np.zeros(3), _rotation([1, 0, 0], np.pi))


# --- the built-in parts --------------------------------------------------------------------------


def test_names_are_the_papers_five_parts_in_order():
    assert objects.names() == ("zigzag", "pipe", "gear", "cat", "connector")


def test_get_is_case_insensitive():
    np.testing.assert_array_equal(objects.get("Gear").keypoints, objects.get("gear").keypoints)


def test_get_unknown_name_lists_the_names():
    with pytest.raises(ValueError, match="zigzag.*pipe.*gear.*cat.*connector"):
        objects.get("teapot")


def test_get_returns_independent_meshes():
    a = objects.get("cat")
    a.mesh.apply_translation([1.0, 0.0, 0.0])
    assert abs(objects.get("cat").mesh.bounds[0, 2]) < 1e-12
    assert np.allclose(objects.get("cat").mesh.bounds[:, :2].sum(axis=0), 0.0, atol=1e-12)


def test_mesh_is_watertight_and_consistently_wound(obj):
    assert obj.mesh.is_watertight and obj.mesh.is_winding_consistent


def test_mesh_has_no_degenerate_faces(obj):
    assert obj.mesh.area_faces.min() > 1e-9  # m^2


def test_volume_is_positive(obj):
    assert obj.mesh.volume > 1e-6  # m^3, i.e. > 1 cm^3


def test_object_frame_origin_is_the_centre_of_the_bounding_box_bottom(obj):
    lo, hi = obj.mesh.bounds
    np.testing.assert_allclose([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]], 0.0, atol=1e-12)


def test_diameter_is_a_few_centimetres(obj):
    assert 0.03 <= obj.diameter <= 0.12


def test_diameter_is_the_largest_vertex_distance(obj):
    assert obj.diameter == pytest.approx(pdist(obj.mesh.vertices).max(), abs=1e-12)


def test_keypoints_are_eight_fps_points_then_the_bounding_box_centre(obj):
    assert obj.keypoints.shape == (9, 3)
    np.testing.assert_allclose(obj.keypoints[-1], obj.mesh.bounds.mean(axis=0), atol=1e-12)


def test_fps_keypoints_lie_on_the_surface(obj):
    assert _distance_to_surface(obj.mesh, obj.keypoints[:-1]).max() < 1e-6


def test_fps_keypoints_are_spread_over_the_part(obj):
    assert pdist(obj.keypoints[:-1]).min() > 0.15 * obj.diameter


def test_keypoints_are_read_only(obj):
    with pytest.raises(ValueError):
        obj.keypoints[0, 0] = 1.0


def test_keypoints_are_deterministic(obj):
    rebuilt = objects.builtin._builtin.__wrapped__(obj.name)
    np.testing.assert_array_equal(rebuilt.keypoints, obj.keypoints)
    assert rebuilt.diameter == obj.diameter


def test_no_rotation_maps_the_keypoints_onto_themselves(obj):
    centre, proper, _ = _candidate_symmetries(obj.mesh)
    assert not any(_maps_onto_itself(obj.keypoints, centre, R) for R in proper)


def test_mesh_has_no_rotational_symmetry(obj):
    centre, proper, _ = _candidate_symmetries(obj.mesh)
    assert _surface_misfit(obj.mesh, proper, centre).min() > SYMMETRY_TOL


def test_mesh_has_no_mirror_symmetry(obj):
    centre, _, improper = _candidate_symmetries(obj.mesh)
    assert _surface_misfit(obj.mesh, improper, centre).min() > SYMMETRY_TOL


def test_builtin_parts_are_not_flagged_symmetric(obj):
    assert obj.symmetric is False


# --- MuJoCo --------------------------------------------------------------------------------------


def _world_vertices(model, data, geom):
    mesh_id = model.geom_dataid[geom]
    start, count = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
    local = model.mesh_vert[start : start + count].astype(float)
    return data.geom_xpos[geom] + local @ data.geom_xmat[geom].reshape(3, 3).T


def test_mjcf_mass_is_density_times_mesh_volume(obj):
    model = mujoco.MjModel.from_xml_string(obj.mjcf_model(density=1000.0))
    assert model.body_mass[1] == pytest.approx(1000.0 * obj.mesh.volume, rel=1e-5)


def test_mjcf_body_frame_is_the_object_frame(obj):
    pos = np.array([0.1, -0.2, 0.3])
    model = mujoco.MjModel.from_xml_string(obj.mjcf_model(pos=pos))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    world = _world_vertices(model, data, model.geom(f"{obj.name}_geom").id)
    np.testing.assert_allclose(world.min(axis=0), obj.mesh.bounds[0] + pos, atol=1e-6)
    np.testing.assert_allclose(world.max(axis=0), obj.mesh.bounds[1] + pos, atol=1e-6)


def test_mjcf_mesh_file_matches_inline_mesh(tmp_path):
    obj = objects.get("gear")
    path = obj.write_mesh(tmp_path)
    xml = (
        f"<mujoco><asset>{obj.mjcf_asset(file=path)}</asset>"
        f"<worldbody>{obj.mjcf_body(density=1000.0, freejoint=True)}</worldbody></mujoco>"
    )
    model = mujoco.MjModel.from_xml_string(xml)
    assert model.nq == 7
    assert model.body_mass[1] == pytest.approx(1000.0 * obj.mesh.volume, rel=1e-5)


# --- load() --------------------------------------------------------------------------------------


def _export(mesh, path):
    mesh.export(path)
    return path


@pytest.mark.parametrize("name", NAMES)
def test_load_round_trip_through_stl(name, tmp_path):
    obj = objects.get(name)
    loaded = objects.load(_export(obj.mesh, tmp_path / f"{name}.stl"), units="m")
    assert loaded.name == name
    assert loaded.diameter == pytest.approx(obj.diameter, abs=1e-6)
    np.testing.assert_allclose(loaded.keypoints, obj.keypoints, atol=1e-4)


@pytest.mark.parametrize("ext", ["obj", "ply"])
def test_load_reads_obj_and_ply(ext, tmp_path):
    obj = objects.get("connector")
    loaded = objects.load(_export(obj.mesh, tmp_path / f"part.{ext}"), name="part")
    assert loaded.name == "part"
    np.testing.assert_allclose(loaded.keypoints, obj.keypoints, atol=1e-4)


def test_load_moves_the_part_into_the_object_frame(tmp_path):
    obj = objects.get("pipe")
    moved = obj.mesh.copy()
    moved.apply_translation([0.3, -0.1, 0.05])
    loaded = objects.load(_export(moved, tmp_path / "pipe.stl"))
    np.testing.assert_allclose(loaded.mesh.bounds, obj.mesh.bounds, atol=1e-6)


def test_load_auto_converts_millimetres_with_a_warning(tmp_path):
    obj = objects.get("gear")
    path = _export(obj.mesh.copy().apply_scale(1000.0), tmp_path / "gear_mm.stl")
    with pytest.warns(UserWarning, match="millimetres"):
        loaded = objects.load(path)
    assert loaded.diameter == pytest.approx(obj.diameter, abs=1e-6)
    np.testing.assert_allclose(loaded.keypoints, obj.keypoints, atol=1e-4)


def test_load_mm_units_convert_silently(tmp_path, recwarn):
    obj = objects.get("zigzag")
    path = _export(obj.mesh.copy().apply_scale(1000.0), tmp_path / "zigzag_mm.stl")
    loaded = objects.load(path, units="mm")
    assert not recwarn.list
    assert loaded.diameter == pytest.approx(obj.diameter, abs=1e-6)


def test_load_turns_an_inside_out_mesh_outward(tmp_path):
    obj = objects.get("cat")
    inverted = obj.mesh.copy()
    inverted.invert()
    loaded = objects.load(_export(inverted, tmp_path / "cat.stl"))
    assert loaded.mesh.volume == pytest.approx(obj.mesh.volume, rel=1e-6)


def test_load_rejects_an_open_mesh(tmp_path):
    mesh = objects.get("gear").mesh.copy()
    mesh.update_faces(np.arange(1, len(mesh.faces)))
    with pytest.raises(ValueError, match="not watertight"):
        objects.load(_export(mesh, tmp_path / "open.stl"))


def test_load_rejects_a_flat_mesh(tmp_path):
    square = np.array([[0, 0, 0], [0.05, 0, 0], [0.05, 0.05, 0], [0, 0.05, 0]], dtype=float)
    flat = trimesh.Trimesh(square, [[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]], process=False)
    with pytest.raises(ValueError, match="zero volume"):
        objects.load(_export(flat, tmp_path / "flat.stl"))


def test_load_missing_file_raises_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.stl"):
        objects.load(tmp_path / "nothing.stl")


def test_load_rejects_unsupported_formats(tmp_path):
    path = tmp_path / "part.step"
    path.write_text("ISO-10303-21;")
    with pytest.raises(ValueError, match="unsupported mesh format"):
        objects.load(path)


def test_load_rejects_an_unreadable_file(tmp_path):
    path = tmp_path / "junk.ply"
    path.write_bytes(b"\x00\x01 this is not a mesh")
    with pytest.raises(ValueError, match="could not read|no triangles"):
        objects.load(path)


def test_load_rejects_a_part_too_small_for_metres(tmp_path):
    path = _export(objects.get("gear").mesh.copy().apply_scale(0.01), tmp_path / "tiny.stl")
    with pytest.raises(ValueError, match="units"):
        objects.load(path, units="m")


def test_load_rejects_a_part_too_large_for_metres(tmp_path):
    path = _export(objects.get("gear").mesh.copy().apply_scale(1000.0), tmp_path / "big.stl")
    with pytest.raises(ValueError, match="units='mm'"):
        objects.load(path, units="m")


def test_load_rejects_unknown_units(tmp_path):
    path = _export(objects.get("gear").mesh, tmp_path / "gear.stl")
    with pytest.raises(ValueError, match="units must be one of"):
        objects.load(path, units="inch")


def test_load_derives_the_requested_number_of_keypoints(tmp_path):
    path = _export(objects.get("pipe").mesh, tmp_path / "pipe.stl")
    assert objects.load(path, n_keypoints=12).keypoints.shape == (13, 3)


def test_load_accepts_a_numpy_integer_keypoint_count(tmp_path):
    path = _export(objects.get("pipe").mesh, tmp_path / "pipe.stl")
    assert objects.load(path, n_keypoints=np.int64(12)).keypoints.shape == (13, 3)


def test_load_rejects_a_boolean_keypoint_count(tmp_path):
    path = _export(objects.get("pipe").mesh, tmp_path / "pipe.stl")
    with pytest.raises(ValueError, match="n_keypoints must be an int"):
        objects.load(path, n_keypoints=True)


@pytest.mark.parametrize("symmetric", ["no", 1, None])
def test_load_rejects_a_symmetric_that_is_not_a_bool(symmetric, tmp_path):
    path = _export(objects.get("pipe").mesh, tmp_path / "pipe.stl")
    with pytest.raises(ValueError, match="symmetric must be a bool"):
        objects.load(path, symmetric=symmetric)


def test_load_stores_a_numpy_bool_symmetric_as_a_bool(tmp_path):
    path = _export(objects.get("pipe").mesh, tmp_path / "pipe.stl")
    assert objects.load(path, symmetric=np.bool_(True)).symmetric is True


@pytest.mark.parametrize("options", [{"n_keypoints": True}, {"symmetric": "no"}])
def test_load_and_user_part_refuse_the_same_options(options, tmp_path):
    path = _export(objects.get("pipe").mesh, tmp_path / "pipe.stl")
    with pytest.raises(ValueError) as by_load:
        objects.load(path, **options)
    with pytest.raises(ValueError) as by_part:
        objects.UserPart(str(path), **options)
    assert str(by_load.value) == str(by_part.value)
