"""Occlusion by ray casting on constructed scenes: a keypoint is hidden exactly when the segment
from the camera centre to it crosses a valid box before reaching it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvs import raycast, so3

CAM = np.array([0.0, 0.0, 1.0])  # a camera 1 m above the table, points on the table


def _boxes(centres, halves, yaws=None, valid=None):
    centres = jnp.asarray(centres, jnp.float64)
    m = centres.shape[0]
    yaws = np.zeros(m) if yaws is None else np.asarray(yaws, float)
    C = jax.vmap(so3.exp)(jnp.stack([jnp.zeros(m), jnp.zeros(m), jnp.asarray(yaws)], -1))
    return raycast.Boxes(
        centre=centres,
        half=jnp.asarray(halves, jnp.float64),
        C=C,
        valid=jnp.ones((m,), bool) if valid is None else jnp.asarray(valid),
    )


def test_point_directly_below_a_box_is_hidden_and_a_point_beside_it_is_not():
    boxes = _boxes([[0.0, 0.0, 0.5]], [[0.05, 0.05, 0.05]])
    pts = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]])
    np.testing.assert_array_equal(raycast.occluded(CAM, pts, boxes), [True, False])


def test_box_behind_the_point_does_not_hide_it():
    # The box is below the table point, beyond it along the ray.
    boxes = _boxes([[0.0, 0.0, -0.5]], [[0.05, 0.05, 0.05]])
    assert not bool(raycast.occluded(CAM, np.zeros((1, 3)), boxes)[0])


def test_box_behind_the_camera_does_not_hide_anything():
    boxes = _boxes([[0.0, 0.0, 1.5]], [[0.2, 0.2, 0.2]])
    pts = np.array([[0.0, 0.0, 0.0], [0.05, 0.05, 0.0]])
    assert not bool(jnp.any(raycast.occluded(CAM, pts, boxes)))


def test_invalid_boxes_are_ignored():
    boxes = _boxes([[0.0, 0.0, 0.5]], [[0.05, 0.05, 0.05]], valid=[False])
    assert not bool(raycast.occluded(CAM, np.zeros((1, 3)), boxes)[0])
    assert not bool(raycast.occluded(CAM, np.zeros((1, 3)), raycast.Boxes.none(jnp.float64))[0])


def test_rotated_box_hides_along_its_long_axis_only():
    # A 40 cm x 2 cm bar at z = 0.5, yawed by 90 degrees: long along y, not x.
    boxes = _boxes([[0.0, 0.0, 0.5]], [[0.2, 0.01, 0.01]], yaws=[np.pi / 2])
    on_y = np.array([[0.0, 0.3, 0.0]])  # the ray to it crosses the bar at y = 0.15
    on_x = np.array([[0.3, 0.0, 0.0]])
    assert bool(raycast.occluded(CAM, on_y, boxes)[0])
    assert not bool(raycast.occluded(CAM, on_x, boxes)[0])


def test_grazing_ray_parallel_to_a_face():
    # A vertical ray along x = 0.05 exactly on the box's face plane counts as inside the slab.
    boxes = _boxes([[0.0, 0.0, 0.5]], [[0.05, 0.05, 0.05]])
    cam = np.array([0.049, 0.0, 1.0])
    inside = np.array([[0.049, 0.0, 0.0]])
    outside = np.array([[0.06, 0.0, 0.0]])
    assert bool(raycast.occluded(cam, inside, boxes)[0])
    assert not bool(raycast.occluded(np.array([0.06, 0.0, 1.0]), outside, boxes)[0])


def test_point_inside_a_box_is_hidden():
    boxes = _boxes([[0.0, 0.0, 0.0]], [[0.05, 0.05, 0.05]])
    assert bool(raycast.occluded(CAM, np.zeros((1, 3)), boxes)[0])


def test_any_of_several_boxes_hides():
    boxes = _boxes([[0.0, 0.0, 0.5], [0.3, 0.0, 0.5]], [[0.05, 0.05, 0.05], [0.05, 0.05, 0.05]])
    pts = np.array([[0.0, 0.0, 0.0], [0.6, 0.0, 0.0], [-0.3, 0.0, 0.0]])
    # The second point's ray passes x = 0.3 at z = 0.5: hidden by the second box.
    np.testing.assert_array_equal(raycast.occluded(CAM, pts, boxes), [True, True, False])


def test_agrees_with_dense_sampling_of_the_segment():
    rng = np.random.default_rng(0)
    boxes = _boxes(
        rng.uniform([-0.1, -0.1, 0.2], [0.1, 0.1, 0.6], (3, 3)),
        rng.uniform(0.02, 0.08, (3, 3)),
        yaws=rng.uniform(0, np.pi, 3),
    )
    pts = np.concatenate([rng.uniform(-0.3, 0.3, (200, 2)), np.zeros((200, 1))], -1)
    got = np.asarray(raycast.occluded(CAM, pts, boxes))
    s = np.linspace(0.0, 1.0, 4001)[:-1]  # strictly before the point
    c, h, R = (np.asarray(x) for x in (boxes.centre, boxes.half, boxes.C))
    want = []
    for p in pts:
        seg = CAM + s[:, None] * (p - CAM)  # (S, 3)
        local = np.einsum("mji,smj->smi", R, seg[:, None, :] - c[None])
        want.append(bool(np.any(np.all(np.abs(local) <= h[None], -1))))
    # Dense sampling can miss a hit thinner than the sample spacing: allow no more than that.
    assert np.mean(got == np.array(want)) >= 0.99
    assert got.sum() > 10 and (~got).sum() > 10  # the scene is a real test


def test_bad_shapes_raise_naming_the_argument():
    boxes = raycast.Boxes.none(jnp.float64)
    with pytest.raises(ValueError, match="points"):
        raycast.occluded(CAM, np.zeros((4, 2)), boxes)
    with pytest.raises(ValueError, match="camera_centre"):
        raycast.occluded(np.zeros(2), np.zeros((4, 3)), boxes)
