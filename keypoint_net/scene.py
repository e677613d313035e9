"""Rendered servo scenes: the eye-in-hand camera's image of a trial's world, frame by frame.

A :class:`ServoScene` holds one MuJoCo model of the part on a table, the scenario's two box
occluders (:class:`jaxvs.scenarios.Scenario`, object frame = world frame), distractor parts and
two lights, and renders the camera image at a pose ``T_co`` (OpenCV axes, :mod:`keypoint_net.render`
conventions and intrinsics, so the network sees the camera it was trained for).

What varies is a pure function of ``(seed, frame)`` and the scenario, so the same trial renders the
same images in any process:

- per trial (``seed``): the part's colour and material, the table's colour, the lights' base
  directions and intensities;
- ``normal`` scenes: a plain table, static lights, sensor noise of 1.5/255;
- ``adverse`` scenes (rendered, not simulated):

  - the standing occluder box where the scenario puts it; the floating box (a hand or a tool)
    slides into view: it starts 25 cm away along a random horizontal direction at a random
    frame in [0, 120) and reaches its scenario position 45 frames (1.5 s) later;
  - lighting jumps: a Poisson number (mean 1.5) of frames in [0, 300) where both lights jump
    to a new direction and intensity (0.15-1.2 of nominal) and stay there;
  - clutter: a textured table, another library part standing at the scenario's distractor
    point and two more 6-15 cm from the part;
  - sensor noise of 3/255.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

from jaxvs import objects
from keypoint_net import render

__all__ = ["SceneParams", "ServoScene", "LIGHT_JUMPS_MEAN", "HAND_SLIDE_FRAMES"]

os.environ.setdefault("MUJOCO_GL", "egl")

LIGHT_JUMPS_MEAN = 1.5
"""Mean number of lighting jumps per 300 frames (10 s) of an adverse episode."""
HAND_SLIDE_FRAMES = 45
"""Frames the floating occluder takes to slide into its place (1.5 s at 30 Hz)."""
_HAND_START_M = 0.25
_N_CLUTTER = 3


@dataclasses.dataclass(frozen=True)
class SceneParams:
    """One trial's scene, host side (NumPy), object frame.

    Attributes:
      occluder_centre: (2, 3) m; ``occluder_half`` (2, 3) half extents, m; ``occluder_C``
        (2, 3, 3) rotations; ``occluder_valid`` (2,) bool (both False in normal scenes).
      distractor: (3,) m, where a distractor part stands (adverse scenes).
      adverse: bool.
      seed: int, the trial's appearance and event seed.
    """

    occluder_centre: np.ndarray
    occluder_half: np.ndarray
    occluder_C: np.ndarray
    occluder_valid: np.ndarray
    distractor: np.ndarray
    adverse: bool
    seed: int


def _scene_xml(model: objects.ObjectModel, cfg: render.RenderConfig) -> str:
    others = [objects.get(n) for n in render.distractor_parts(model)]
    assets = [model.mjcf_asset()] + [o.mjcf_asset() for o in others]
    assets += [
        '<material name="sv_part"/>',
        '<material name="sv_plain" rgba="0.6 0.6 0.6 1"/>',
        '<texture name="sv_clutter_tex" type="2d" builtin="checker" width="512" height="512" '
        'rgb1="0.55 0.5 0.45" rgb2="0.25 0.3 0.35" mark="random" random="0.08" '
        'markrgb="0.9 0.9 0.8"/>',
        '<material name="sv_clutter" texture="sv_clutter_tex" texrepeat="12 12"/>',
    ]
    dis = []
    for i, o in enumerate(others):
        dis.append(
            f'<body name="sv_mesh{i}" mocap="true" pos="0 0 -1000"><geom type="mesh" '
            f'mesh="{o.name}_mesh" contype="0" conaffinity="0"/></body>'
        )
    for i in range(2):
        dis.append(
            f'<body name="sv_box{i}" mocap="true" pos="0 0 -1000"><geom type="box" '
            f'size="0.01 0.01 0.01" rgba="0.8 0.55 0.4 1" contype="0" conaffinity="0"/></body>'
        )
    lights = "".join(
        f'<light name="sv_light{i}" pos="0 0 1" dir="0 0 -1" directional="false"/>'
        for i in range(2)
    )
    table = (
        '<geom name="sv_table" type="plane" size="1 1 0.01" pos="0 0 -0.0005" '
        'material="sv_plain" contype="0" conaffinity="0"/>'
    )
    return (
        f'<mujoco model="sv_scene"><statistic extent="1" center="0 0 0"/>'
        f'<visual><map znear="0.005" zfar="20"/><quality shadowsize="2048"/>'
        f'<global offwidth="{max(cfg.width, 640)}" offheight="{max(cfg.height, 480)}" '
        f'fovy="{cfg.fovy}"/></visual>'
        f"<asset>{''.join(assets)}</asset><worldbody>{lights}{table}{model.mjcf_body()}"
        f'<body name="sv_cam" mocap="true"><camera name="sv_cam" fovy="{cfg.fovy}"/></body>'
        f"{''.join(dis)}</worldbody></mujoco>"
    )


class ServoScene(render.MocapCamera):
    """Renders a part's servo scenes; holds a MuJoCo model and an offscreen context.

    ``ServoScene(part, cfg).render(T_co, frame, params)`` -> (H, W, 3) uint8, deterministic in
    ``(T_co, frame, params)``. ``cfg`` gives the image size and field of view (the weights'
    :class:`keypoint_net.render.RenderConfig`); ``K`` is :func:`keypoint_net.render.camera_matrix`.
    """

    def __init__(self, model: objects.ObjectModel | str, cfg: render.RenderConfig | None = None):
        import mujoco

        self._mj = mujoco
        self.model = objects.get(model) if isinstance(model, str) else model
        self.cfg = render.RenderConfig() if cfg is None else cfg
        self.K = render.camera_matrix(self.cfg)
        self.m = mujoco.MjModel.from_xml_string(_scene_xml(self.model, self.cfg))
        self.d = mujoco.MjData(self.m)
        render._gl_backend()
        self.gl = mujoco.Renderer(self.m, self.cfg.height, self.cfg.width)
        name = lambda t, n: mujoco.mj_name2id(self.m, t, n)  # noqa: E731
        G, B, M = mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_MATERIAL
        self.part_geom = name(G, f"{self.model.name}_geom")
        self.table_geom = name(G, "sv_table")
        self.mat_part, self.mat_plain, self.mat_clutter = (
            name(M, "sv_part"), name(M, "sv_plain"), name(M, "sv_clutter"),
        )  # fmt: skip
        self.m.geom_matid[self.part_geom] = self.mat_part
        mocap = lambda n: int(self.m.body_mocapid[name(B, n)])  # noqa: E731
        self.cam_mocap = mocap("sv_cam")
        self.box_mocap = [mocap(f"sv_box{i}") for i in range(2)]
        self.box_geom = [int(self.m.body_geomadr[name(B, f"sv_box{i}")]) for i in range(2)]
        n_parts = len(render.distractor_parts(self.model))
        self.mesh_mocap = [mocap(f"sv_mesh{i}") for i in range(n_parts)]
        self.cam_id = name(mujoco.mjtObj.mjOBJ_CAMERA, "sv_cam")
        self._bottom = {}  # distractor part -> z offset standing it on the table

    # -- the trial's scene at a frame --------------------------------------------------------

    def _look(self, rng: np.random.Generator, adverse: bool) -> dict:
        """Per-trial appearance; returns the lights' base parameters."""
        m = self.m
        grey = rng.uniform(0.35, 0.9)
        tint = rng.uniform(-0.08, 0.08, 3)
        m.mat_rgba[self.mat_part] = [*np.clip(grey + tint, 0, 1), 1.0]
        m.mat_specular[self.mat_part] = rng.uniform(0.1, 0.6)
        m.mat_shininess[self.mat_part] = rng.uniform(0.1, 0.6)
        m.geom_matid[self.table_geom] = self.mat_clutter if adverse else self.mat_plain
        m.mat_rgba[self.mat_plain] = [*rng.uniform(0.25, 0.6, 3), 1.0]
        for g in self.box_geom:
            m.geom_rgba[g] = [*rng.uniform(0.2, 0.9, 3), 1.0]
        hl = m.vis.headlight
        hl.ambient[:] = 0.25
        hl.diffuse[:] = 0.35
        hl.specular[:] = 0.1
        dirs = []
        for _ in range(2):
            d = rng.normal(size=3)
            d[2] = abs(d[2]) + 0.8
            dirs.append(d / np.linalg.norm(d))
        return {"dirs": dirs, "gain": rng.uniform(0.5, 0.8, 2)}

    def _set_lights(self, dirs, gains) -> None:
        m = self.m
        for i in range(2):
            pos = dirs[i] * 1.2
            m.light_pos[i] = pos
            m.light_dir[i] = -pos / np.linalg.norm(pos)
            m.light_diffuse[i] = gains[i]
            m.light_specular[i] = 0.3 * gains[i]
            m.light_ambient[i] = 0.0
            m.light_active[i] = 1

    def _events(self, seed: int) -> dict:
        """The adverse episode's event schedule (a pure function of the seed)."""
        rng = np.random.default_rng([int(seed), 0x5E7E])
        n = int(min(rng.poisson(LIGHT_JUMPS_MEAN), 6))
        jumps = []
        for t in np.sort(rng.integers(0, 300, n)):
            dirs = []
            for _ in range(2):
                d = rng.normal(size=3)
                d[2] = abs(d[2]) + 0.2
                dirs.append(d / np.linalg.norm(d))
            jumps.append((int(t), dirs, rng.uniform(0.15, 1.2, 2)))
        a = rng.uniform(0, 2 * np.pi)
        return {
            "jumps": jumps,
            "hand_start": int(rng.integers(0, 120)),
            "hand_dir": np.array([math.cos(a), math.sin(a), 0.0]),
            "clutter": [
                (
                    int(rng.integers(len(self.mesh_mocap))),
                    rng.uniform(0.06, 0.15),
                    rng.uniform(0, 2 * np.pi),
                    rng.uniform(0, 2 * np.pi),
                )
                for _ in range(_N_CLUTTER - 1)
            ],  # fmt: skip
            "distractor_part": int(rng.integers(len(self.mesh_mocap))),
            "distractor_yaw": rng.uniform(0, 2 * np.pi),
        }

    def _stand(self, i: int, xy: np.ndarray, yaw: float) -> None:
        """Stand distractor part ``i`` on the table at ``xy`` (object frames: z up, bottom at 0)."""
        self.d.mocap_pos[self.mesh_mocap[i]] = [xy[0], xy[1], 0.0]
        self.d.mocap_quat[self.mesh_mocap[i]] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]

    def _place_scene(self, frame: int, p: SceneParams) -> None:
        rng = np.random.default_rng([int(p.seed), 0x5CE7])
        base = self._look(rng, bool(p.adverse))
        for i in self.mesh_mocap + self.box_mocap:
            self.d.mocap_pos[i] = render._FAR
        dirs, gains = base["dirs"], base["gain"]
        if p.adverse:
            ev = self._events(p.seed)
            for t, jd, jg in ev["jumps"]:
                if frame >= t:
                    dirs, gains = jd, jg * base["gain"]
            used = {ev["distractor_part"]}
            self._stand(ev["distractor_part"], np.asarray(p.distractor)[:2], ev["distractor_yaw"])
            for k, r, a, yaw in ev["clutter"]:
                if k in used:
                    continue
                used.add(k)
                self._stand(k, np.array([r * math.cos(a), r * math.sin(a)]), yaw)
            for j in range(2):
                if not p.occluder_valid[j]:
                    continue
                centre = np.asarray(p.occluder_centre[j], np.float64)
                if j == 1:  # the floating box slides in
                    s = np.clip((frame - ev["hand_start"]) / HAND_SLIDE_FRAMES, 0.0, 1.0)
                    centre = centre + (1.0 - s) * _HAND_START_M * ev["hand_dir"]
                self.d.mocap_pos[self.box_mocap[j]] = centre
                self.d.mocap_quat[self.box_mocap[j]] = render._mat_to_quat(
                    np.asarray(p.occluder_C[j], np.float64)
                )
                self.m.geom_size[self.box_geom[j]] = np.asarray(p.occluder_half[j], np.float64)
        self._set_lights(dirs, gains)

    def _draw(self, T_co, frame: int, params: SceneParams, segmentation: bool) -> np.ndarray:
        self._set_camera(T_co)
        self._place_scene(int(frame), params)
        self._mj.mj_forward(self.m, self.d)
        if segmentation:
            self.gl.enable_segmentation_rendering()
        else:
            self.gl.disable_segmentation_rendering()
        self.gl.update_scene(self.d, camera=self.cam_id)
        return self.gl.render()

    def visible_mask(self, T_co: np.ndarray, frame: int, params: SceneParams) -> np.ndarray:
        """(H, W) bool: the part's visible pixels in that frame (occluders and clutter hide it)."""
        seg = self._draw(T_co, frame, params, True)
        return (seg[..., 0] == self.part_geom) & (seg[..., 1] == int(self._mj.mjtObj.mjOBJ_GEOM))

    def render(self, T_co: np.ndarray, frame: int, params: SceneParams) -> np.ndarray:
        """The (H, W, 3) uint8 image at camera pose ``T_co`` (4, 4) in frame ``frame``."""
        img = self._draw(T_co, frame, params, False)
        rng = np.random.default_rng([int(params.seed), int(frame), 0x401])
        # Sensor noise drawn in float32 and applied in place: cheaper than float64 draws, in the
        # render processes' own time beside the GL pass, and precise enough for 8-bit pixels.
        x = rng.standard_normal(img.shape, dtype=np.float32)
        x *= 3.0 if params.adverse else 1.5
        x += img
        x += 0.5
        return np.clip(x, 0, 255, out=x).astype(np.uint8)
