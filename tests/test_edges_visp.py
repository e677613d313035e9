"""ViSP's model-based edge tracker as the reference of ``jaxvs.edges.refine``, on the same cases.

``benchmarks/edge_cases.py`` renders held-out images with start poses 3-8 px (keypoint RMS) off;
``benchmarks/visp_mbt.py`` writes the part as a ViSP .cao model (crease edges and straight
tubes' contours tracked, faces as occluders) and runs ``examples/visp_mbt`` (C++,
``vpMbEdgeTracker``) on them. The tests check that the reference is wired right (ViSP improves
the starts) and that ``jaxvs.edges.refine`` does at least as well as ViSP on the same cases
(within 0.1 px of its median final error).

The ViSP tests run when Debian's ViSP and nlohmann-json development packages (and cmake, g++)
are installed, or when ``JAXVS_VISP=1`` (then they ``apt-get install`` them first, so it is
opt-in). Otherwise they skip and say why. The build uses ``nice -n 10``. The tests of
the cases and of the .cao model need none of it.
"""

from __future__ import annotations

import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from helpers import require_visp  # noqa: E402

from benchmarks import edge_cases, visp_mbt  # noqa: E402
from jaxvs import objects  # noqa: E402

pytestmark = pytest.mark.slow

PACKAGES = ["libvisp-dev", "nlohmann-json3-dev", "cmake", "g++"]
HEADERS = ["/usr/include/nlohmann/json.hpp"]
TOOLS = ("cmake", "g++")
PARTS = ("zigzag", "gear")
N_CASES = 8
START_PX = (3.0, 8.0)


@pytest.fixture(scope="module")
def visp_build(tmp_path_factory):
    """The build folder of examples/visp_mbt (built once per module)."""
    require_visp(PACKAGES, HEADERS, TOOLS, "ViSP edge tracker build")
    build = tmp_path_factory.mktemp("visp_mbt_build")
    visp_mbt.build(build)
    return build


@pytest.fixture(scope="module")
def part_cases():
    """``{part: (ObjectModel, cases)}``: 8 normal renders per part, 3-8 px starts."""
    return {p: (objects.get(p), edge_cases.cases(p, N_CASES, start_px=START_PX)) for p in PARTS}


@pytest.fixture(scope="module")
def visp_results(visp_build, part_cases, tmp_path_factory):
    """``{part: final keypoint errors (n,), px}`` of ViSP (one track() per image)."""
    out = {}
    for p, (obj, cs) in part_cases.items():
        work = tmp_path_factory.mktemp(f"visp_mbt_{p}")
        poses, ms = visp_mbt.run(cs, obj, visp_build, work)
        assert poses.shape == (len(cs), 4, 4) and ms.shape == (len(cs),)
        assert np.isfinite(poses).all() and (ms > 0).all()
        T_true = np.stack([c.T_true for c in cs])
        out[p] = edge_cases.keypoint_rms_px(poses, T_true, obj.keypoints, cs[0].K)
    return out


def _starts(cs) -> np.ndarray:
    return np.array([c.start_px for c in cs])


def test_cases_start_at_the_drawn_keypoint_error(part_cases):
    for obj, cs in part_cases.values():
        start = _starts(cs)
        assert ((start >= START_PX[0] - 1e-6) & (start <= START_PX[1] + 1e-6)).all()
        for c in cs:
            assert c.rgb.shape == (480, 640, 3) and c.rgb.dtype == np.uint8
            np.testing.assert_allclose(c.K[:2, 2], [319.5, 239.5])
            err = edge_cases.keypoint_rms_px(c.T_start, c.T_true, obj.keypoints, c.K)
            np.testing.assert_allclose(err, c.start_px, rtol=1e-9)
            np.testing.assert_allclose(c.T_start[:3, :3] @ c.T_start[:3, :3].T, np.eye(3),
                                       atol=1e-12)  # fmt: skip


def test_write_cao_tracks_the_creases_and_keeps_faces_as_occluders(tmp_path):
    # The L-bracket: 18 straight edges (the inner concave one too) and its 8 planar faces.
    cao = visp_mbt.write_cao(visp_mbt.l_bracket(), tmp_path / "l.cao")
    assert (cao.n_lines, cao.n_crease_edges, cao.n_polygons, cao.n_cylinders) == (18, 18, 8, 0)
    text = cao.path.read_text()
    assert text.count("name=crease") == 18 and text.count("name=occluder") == 8
    # The gear: no tracked edge inside a flat face or on the bore's seams; the faces merge into
    # far fewer occluder polygons than triangles.
    gear = objects.get("gear")
    cao = visp_mbt.write_cao(gear, tmp_path / "gear.cao", crease_deg=30.0)
    angles = np.degrees(gear.mesh.face_adjacency_angles)
    assert cao.n_crease_edges == int(np.sum(angles > 30.0))
    assert cao.n_lines <= cao.n_crease_edges and cao.n_polygons < len(gear.mesh.faces) / 4
    # Cylinders: the pipe's two straight legs (r = 6 mm; not its bore), the connector's 5 pins.
    for part, n, r in (("pipe", 2, 0.006), ("connector", 5, 0.0018)):
        cao = visp_mbt.write_cao(objects.get(part), tmp_path / f"{part}.cao")
        assert cao.n_cylinders == n
        cyl = cao.path.read_text().split("# 3D cylinders\n")[1].splitlines()[1 : n + 1]
        np.testing.assert_allclose([float(c.split()[2]) for c in cyl], r, rtol=1e-6)
    with pytest.raises(ValueError, match="occluder_deg"):
        visp_mbt.write_cao(gear, tmp_path / "bad.cao", crease_deg=10.0, occluder_deg=10.0)


@pytest.mark.parametrize("part", PARTS)
def test_visp_improves_the_starts(part, part_cases, visp_results):
    _, cs = part_cases[part]
    assert np.median(visp_results[part]) < np.median(_starts(cs))


@pytest.mark.parametrize("part", PARTS)
def test_edges_refine_no_worse_than_visp(part, part_cases, visp_results):
    import jax

    from jaxvs import edges

    obj, cs = part_cases[part]
    em = edges.model(obj)
    K = cs[0].K
    refine = jax.jit(lambda img, T: edges.refine(img, T, em, K))
    poses = np.stack([np.asarray(refine(c.rgb, c.T_start)[0], np.float64) for c in cs])
    T_true = np.stack([c.T_true for c in cs])
    err = edge_cases.keypoint_rms_px(poses, T_true, obj.keypoints, K)
    visp = visp_results[part]
    assert np.median(err) <= np.median(visp) + 0.1, (
        f"{part}: edges.refine median {np.median(err):.3f} px, ViSP {np.median(visp):.3f} px"
    )
