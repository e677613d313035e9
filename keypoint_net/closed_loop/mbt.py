"""The model-based-tracker mode of the network detector (``mode="mbt"``), ViSP's classic
pipeline for textureless parts: the network initialises the pose once, the edges track it from
then on.

:func:`mbt_init` (``Detector.measure``: the episode's first frame, a teach-by-showing's frames)
runs the network, PnP and the edge refinement as :func:`keypoint_net.closed_loop.frames.
refine_with_network` does, the tracked pose (where ``state.tracking``) one more start.
:func:`mbt_track` (``Detector.measure_active``: every later frame) refines from the tracked pose
alone, without the network. The tracked pose becomes the refined one where the refinement is
trusted and stays otherwise (at initialisation a failed refinement starts the track at the PnP
pose, where PnP found one); the measurement is the keypoints of the refined pose, or none
(``frame_ok`` False) where the refinement failed.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxvs import edges
from keypoint_net.closed_loop.frames import (
    Setup,
    consts,
    from_pose,
    image_of,
    recorded,
    refine_with_network,
)
from keypoint_net.closed_loop.options import NOT_A_POSE, NetworkDetectorState

__all__ = ["mbt_init", "mbt_track"]


def mbt_init(c: Setup, st: NetworkDetectorState, key, T_co):
    """Start (or restart) the track from the network on the frame at ``T_co`` (4, 4)."""
    dtype = T_co.dtype
    image = image_of(c, st, T_co, True)
    T_prev = st.T_track.astype(dtype)
    _, T_pnp, pnp_ok, T_ref, info = refine_with_network(c, image, key, dtype, T_prev, st.tracking)
    K, X_o = consts(c, dtype)
    T_track = jnp.where(info.ok, T_ref, jnp.where(pnp_ok, T_pnp, T_prev))
    st_n = recorded(st, info, T_track, st.tracking | info.ok | pnp_ok)
    return st_n, from_pose(c, T_ref, info.cov, info.ok, K, X_o)


def mbt_track(c: Setup, st: NetworkDetectorState, key, T_co, active):
    """Refine the tracked pose on the frame at ``T_co`` (4, 4), without the network."""
    dtype = T_co.dtype
    image = image_of(c, st, T_co, active)
    K, X_o = consts(c, dtype)
    T_prev = st.T_track.astype(dtype)
    start = jnp.where(st.tracking, T_prev, jnp.asarray(NOT_A_POSE, dtype))
    T_ref, info = edges.refine(image, start, c.edge_model, K, c.refine_cfg)
    T_track = jnp.where(info.ok, T_ref, T_prev)
    return recorded(st, info, T_track, st.tracking), from_pose(c, T_ref, info.cov, info.ok, K, X_o)
