"""The object library: the paper's five textureless parts as procedural meshes, and user CAD parts.

The paper servoes on five textureless parts, Zigzag, Pipe, Gear, Cat and Connector, whose CAD
models it does not publish. They are built here from a few lines of geometry each, in metres,
watertight and with outward normals, and none has a rotational symmetry (so a pose is defined) or a
mirror symmetry:

- ``zigzag``: a bar 7 mm wide and 9 mm high bent into four straight legs of unequal length
  (30, 20, 26, 14 mm) at +-45 degrees, with a wide chamfer along one top edge only.
- ``pipe``: a tube (outer radius 6 mm, bore 4 mm) with legs of 28 and 16 mm joined by a 90 degree
  bend, a flange on the long leg only, and one lug on the flange, out of the bend plane.
- ``gear``: a spur gear of 14 teeth with one tooth missing, a keyway in its bore at 100 degrees
  from the gap, and a hub with a set-screw boss on one face only.
- ``cat``: a sitting cat's silhouette (ears of different height, tail curled to one side) lying
  flat, in relief: tail 5 mm, body 8 mm, head 11 mm thick.
- ``connector``: a 4 x 2 housing of 9 mm cells with one lower corner (a keying step) and five pins
  in a pattern with no symmetry.

Object frame (all five and every mesh :func:`load` returns): the origin is the centre of the bottom
face of the axis-aligned bounding box, z up, so the part rests on the table plane ``z = 0`` with the
origin under its middle. Lengths in metres.

Keypoints follow PVNet (Peng et al. 2019): ``N`` points by farthest point sampling (FPS) over
10,000 points spread over the surface, starting from the point farthest from their centroid (the
centroid stays in the FPS distance, as PVNet's ``farthest_point_sampling(init_center=True)`` does),
then the centre of the bounding box, last: ``keypoints`` has shape ``(N + 1, 3)``. The surface
points come from a low-discrepancy sequence (area-stratified triangle choice, R2 sequence inside
each triangle), not from a random generator, so keypoints are the same on every run and platform
for the same mesh. ``diameter`` is the largest distance between two vertices (BOP, LINEMOD).

A user's part travels as a :class:`UserPart`: its file and the :func:`load` options (units,
keypoint count, symmetry), frozen and hashable, so it can key caches and be stored as JSON
(:meth:`UserPart.to_json`, :func:`user_part`) next to whatever was made from it.

Wherever a part is asked for (``jaxvs evaluate --objects``, ``--object`` of the other commands,
:func:`jaxvs.evaluation.evaluate`), it is a built-in name or the path of the user's CAD file:
:func:`part` and :func:`parts` resolve either (:func:`is_path` says which a string is), and
:func:`part_source` says where a part comes from without loading it. A file's part is named by
the file's stem (``brackets/lbracket.stl`` is ``"lbracket"``), so that stem must differ from the
built-in names and from the other parts' names.

For MuJoCo, :meth:`ObjectModel.mjcf_asset` writes the mesh inline (``<mesh vertex=... face=...>``,
no file needed) or refers to a file from :meth:`ObjectModel.write_mesh`;
:meth:`ObjectModel.mjcf_body` writes a body with the mesh geom, and :meth:`ObjectModel.mjcf_model`
a complete model.

The package, one concept per module: :mod:`~jaxvs.sensing.objects.model` (:class:`ObjectModel`,
:class:`UserPart` and their I/O), :mod:`~jaxvs.sensing.objects.cad` (loading a user's CAD file:
checks, object frame, diameter, keypoints), :mod:`~jaxvs.sensing.objects.shapes` (the mesh
building blocks of the built-in parts), :mod:`~jaxvs.sensing.objects.builtin` (the five parts)
and :mod:`~jaxvs.sensing.objects.resolve` (a part given by name or by path).
"""

from jaxvs.sensing.objects.builtin import get, names
from jaxvs.sensing.objects.cad import load
from jaxvs.sensing.objects.model import ObjectModel, UserPart, user_part
from jaxvs.sensing.objects.resolve import is_path, part, part_source, parts

__all__ = [
    "ObjectModel",
    "UserPart",
    "get",
    "is_path",
    "load",
    "names",
    "part",
    "part_source",
    "parts",
    "user_part",
]
