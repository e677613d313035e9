"""The paper's five textureless parts, built from a few lines of geometry each (dimensions in
mm, converted at the end); the package docstring (:mod:`jaxvs.sensing.objects`) describes them."""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import trimesh

from jaxvs._checks import choice
from jaxvs.sensing.objects.cad import _MM, _model
from jaxvs.sensing.objects.model import ObjectModel
from jaxvs.sensing.objects.shapes import (
    _angles,
    _grid_faces,
    _interp_periodic,
    _polar,
    _solid,
    _sweep,
    _terraces,
)

_NAMES = ("zigzag", "pipe", "gear", "cat", "connector")


def names() -> tuple[str, ...]:
    """The built-in parts, in the paper's order."""
    return _NAMES


def get(name: str) -> ObjectModel:
    """The built-in part ``name`` (case-insensitive): one of :func:`names`."""
    key = choice(str(name).lower(), "name", _NAMES)
    model = _builtin(key)
    return dataclasses.replace(model, mesh=model.mesh.copy())


def _zigzag() -> trimesh.Trimesh:
    lengths, angle = (30.0, 20.0, 26.0, 14.0), np.radians(45.0)
    width, height, chamfer = 7.0, 9.0, 4.5
    heading = np.array([angle if i % 2 == 0 else -angle for i in range(len(lengths))])
    step = np.stack([np.cos(heading), np.sin(heading)], 1) * np.asarray(lengths)[:, None]
    path = np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)])
    normal = np.stack([-np.sin(heading), np.cos(heading)], 1)  # left of each leg
    # Mitred joints: the cross-section at a joint lies along the bisector, stretched.
    miter = np.concatenate([normal[:1], normal[:-1] + normal[1:], normal[-1:]])
    miter /= np.linalg.norm(miter, axis=1, keepdims=True)
    miter /= np.sum(miter * np.concatenate([normal[:1], normal]), axis=1, keepdims=True)
    half = width / 2
    profile = np.array(  # (u along the left normal, z), chamfer on the left top edge only
        [
            [-half, 0.0],
            [half, 0.0],
            [half, height - chamfer],
            [half - chamfer, height],
            [-half, height],
        ]
    )
    xy = path[None, :, :] + profile[:, None, :1] * miter[None, :, :]
    z = np.broadcast_to(profile[:, None, 1:], xy.shape[:2] + (1,))
    return _solid([_sweep(np.concatenate([xy, z], axis=-1) * _MM, closed=False)], "zigzag")


def _pipe() -> trimesh.Trimesh:
    leg_a, leg_b, bend, bend_angle = 28.0, 16.0, 14.0, np.pi / 2
    r_out, r_in, r_flange, t_flange = 6.0, 4.0, 10.0, 3.0
    lug, lug_at, lug_half_width = 5.0, np.radians(60.0), np.radians(35.0)
    arc = bend * bend_angle
    length = leg_a + arc + leg_b
    s = np.unique(
        np.concatenate([[0.0, t_flange, leg_a, length], leg_a + np.linspace(0.0, arc, 13)])
    )
    theta = np.arange(64) * (2 * np.pi / 64)  # around the tube, 0 = left of the path, pi/2 = up
    dtheta = np.angle(np.exp(1j * (theta - lug_at)))
    r_f = r_flange + lug * np.where(
        np.abs(dtheta) < lug_half_width, 0.5 + 0.5 * np.cos(np.pi * dtheta / lug_half_width), 0.0
    )
    # Profile loop in (arc length, radius): flange face, outer wall, far end, bore, near end.
    outer_s = s[s > t_flange]
    loop_s = np.concatenate([[0.0, t_flange, t_flange], outer_s, s[::-1]])
    n = len(loop_s)
    loop_r = np.empty((n, len(theta)))
    loop_r[0] = loop_r[1] = r_f
    loop_r[2 : 3 + len(outer_s)] = r_out
    loop_r[3 + len(outer_s) :] = r_in

    def centre_and_left(si):
        phi = np.clip((si - leg_a) / bend, 0.0, bend_angle)
        c = np.array([leg_a + bend * np.sin(phi), bend * (1 - np.cos(phi))])
        c = c + np.array([min(si, leg_a) - leg_a, 0.0])
        c = c + max(si - leg_a - arc, 0.0) * np.array([np.cos(phi), np.sin(phi)])
        return c, np.array([-np.sin(phi), np.cos(phi)])

    frames = [centre_and_left(si) for si in loop_s]
    c = np.array([f[0] for f in frames])[:, None, :]
    left = np.array([f[1] for f in frames])[:, None, :]
    xy = c + loop_r[..., None] * np.cos(theta)[None, :, None] * left
    z = loop_r * np.sin(theta)[None, :]
    grid = np.concatenate([xy, z[..., None]], axis=-1)
    return _solid([_sweep(grid * _MM, closed=True)], "pipe")


def _gear() -> trimesh.Trimesh:
    teeth, r_root, r_tip = 14, 21.0, 25.0
    r_bore, key_width, key_depth, key_at = 5.0, 2.4, 1.8, np.radians(100.0)
    r_hub, thickness, hub_height = 9.0, 8.0, 5.0
    boss_r, boss_at = 13.5, np.radians(40.0)  # a set-screw boss on the hub
    pitch = 2 * np.pi / teeth
    centres = np.arange(1, teeth) * pitch  # tooth 0 is missing
    frac = np.array([-0.3, -0.12, 0.12, 0.3])
    out_at = (centres[:, None] + frac * pitch).ravel()
    out_r = np.tile([r_root, r_tip, r_tip, r_root], teeth - 1)
    half = key_width / 2
    bottom = r_bore + key_depth
    edge, corner = math.asin(half / r_bore), math.atan2(half, bottom)
    in_at = key_at + np.array([-edge, -corner, corner, edge])
    in_r = np.array([r_bore, math.hypot(bottom, half), math.hypot(bottom, half), r_bore])
    hub_at = boss_at + np.radians([-18.0, -10.0, 10.0, 18.0])
    hub_r = np.array([r_hub, boss_r, boss_r, r_hub])
    theta = _angles(np.concatenate([out_at, in_at, hub_at]), np.radians(3.75))
    ro = _interp_periodic(theta, out_at, out_r)
    ri = _interp_periodic(
        theta, np.concatenate([in_at, [key_at + np.pi]]), np.concatenate([in_r, [r_bore]])
    )
    ri = np.where(np.abs(np.angle(np.exp(1j * (theta - key_at)))) < edge, ri, r_bore)
    rh = _interp_periodic(
        theta, np.concatenate([hub_at, [boss_at + np.pi]]), np.concatenate([hub_r, [r_hub]])
    )
    top = thickness + hub_height
    profile = [(ri, 0.0), (ro, 0.0), (ro, thickness), (rh, thickness), (rh, top), (ri, top)]
    grid = np.stack([_polar(r, theta, np.full_like(theta, zz)) for r, zz in profile])
    return _solid([_sweep(grid * _MM, closed=True)], "gear")


# fmt: off
_CAT_OUTLINE = np.array(  # a sitting cat, mm, x right, y up, counter-clockwise from the paws
    [
        [-14.0, 0.0], [16.0, 0.0], [24.0, 1.5], [30.0, 5.5], [33.0, 12.0], [32.5, 19.0],
        [29.5, 23.5], [27.0, 21.5], [28.5, 15.0], [27.0, 9.5], [22.0, 6.5], [17.5, 7.0],
        [18.5, 15.0], [17.0, 23.0], [12.5, 30.0], [14.5, 35.0], [15.0, 41.0], [14.0, 45.5],
        [15.5, 54.0], [8.5, 49.0], [2.0, 50.0], [-4.0, 50.0], [-9.5, 49.5], [-13.0, 58.0],
        [-15.0, 46.0], [-15.5, 40.0], [-13.5, 34.5], [-11.0, 30.5], [-15.0, 24.0],
        [-17.0, 16.0], [-16.5, 8.0],
    ]
)
# fmt: on


def _cat() -> trimesh.Trimesh:
    # A relief: tail 5 mm, body 8 mm, head and ears 11 mm thick, cut along the tail's root (1-11)
    # and the neck (14-27).
    n = len(_CAT_OUTLINE)
    tail = list(range(1, 12))
    head = list(range(14, 28))
    body = [*range(27, n), 0, 1, 11, 12, 13, 14]
    parts = _terraces(_CAT_OUTLINE, [(tail, 5.0), (body, 8.0), (head, 11.0)])
    return _solid([(v * _MM, f) for v, f in parts], "cat")


def _connector() -> trimesh.Trimesh:
    cell, k = 9.0, 16  # cell size; boundary samples per cell, at 2 pi i / k (corners included)
    heights = {(i, j): 10.0 for i in range(4) for j in range(2)}
    heights[(3, 1)] = 5.0  # keying step
    pins = {(0, 0), (1, 0), (2, 0), (0, 1), (2, 1)}
    pin_radius, pin_height = 1.8, 6.0
    levels = sorted({0.0, *heights.values()})
    theta = np.arange(k) * (2 * np.pi / k)
    square = np.stack([np.cos(theta), np.sin(theta)], 1)
    square = square / np.abs(square).max(axis=1, keepdims=True) * (cell / 2)
    circle = np.stack([np.cos(theta), np.sin(theta)], 1) * pin_radius
    q = k // 4
    sides = {  # (neighbour offset, boundary indices along that side, counter-clockwise)
        (1, 0): np.arange(-q // 2, q // 2 + 1) % k,
        (0, 1): np.arange(q // 2, q // 2 + q + 1) % k,
        (-1, 0): np.arange(q // 2 + q, q // 2 + 2 * q + 1) % k,
        (0, -1): np.arange(q // 2 + 2 * q, q // 2 + 3 * q + 1) % k,
    }
    ring = np.arange(k)
    nxt = (ring + 1) % k
    parts = []

    def lift(xy, zz):
        return np.concatenate([xy, np.full((len(xy), 1), zz)], axis=1)

    for (i, j), h in heights.items():
        c = (np.array([i, j]) + 0.5) * cell
        edge = c + square
        centre = np.zeros_like(ring)  # fan centre is vertex 0 of its part
        parts.append(
            (
                np.concatenate([lift(c[None], 0.0), lift(edge, 0.0)]),
                np.stack([centre, nxt + 1, ring + 1], 1),
            )
        )
        if (i, j) in pins:
            top_z = h + pin_height
            v = np.concatenate(
                [lift(c[None], top_z), lift(edge, h), lift(c + circle, h), lift(c + circle, top_z)]
            )
            e, p, t = 1 + ring, 1 + k + ring, 1 + 2 * k + ring
            e1, p1, t1 = 1 + nxt, 1 + k + nxt, 1 + 2 * k + nxt
            f = [
                np.stack([e, e1, p1], 1),
                np.stack([e, p1, p], 1),  # annulus around the pin
                np.stack([p, p1, t1], 1),
                np.stack([p, t1, t], 1),  # pin wall
                np.stack([centre, t, t1], 1),
            ]  # pin top
            parts.append((v, np.concatenate(f)))
        else:
            parts.append(
                (
                    np.concatenate([lift(c[None], h), lift(edge, h)]),
                    np.stack([centre, ring + 1, nxt + 1], 1),
                )
            )
        for (di, dj), idx in sides.items():
            z_lo = heights.get((i + di, j + dj), 0.0)
            zs = [zz for zz in levels if z_lo <= zz <= h]
            if len(zs) < 2:
                continue
            wall = np.stack([lift(edge[idx], zz) for zz in zs], axis=1)  # (points, levels, 3)
            parts.append((wall.reshape(-1, 3), _grid_faces(len(idx), len(zs), False, False)))
    return _solid([(v * _MM, f) for v, f in parts], "connector")


_BUILDERS = {
    "zigzag": _zigzag,
    "pipe": _pipe,
    "gear": _gear,
    "cat": _cat,
    "connector": _connector,
}


@functools.cache
def _builtin(name: str) -> ObjectModel:
    return _model(name, _BUILDERS[name](), 8, False)
