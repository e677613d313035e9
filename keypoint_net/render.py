"""Domain-randomised MuJoCo renders of one part: RGB, visible mask, exact 2D keypoints and pose.

Conventions (jaxvs CONVENTIONS.md): ``T_co`` maps object points into the OpenCV camera frame
(x right, y down, z forward); ``u = fx X/Z + cx``, ``v = fy Y/Z + cy`` with pixel ``(row i, col
j)`` centred at ``(u, v) = (j, i)``. MuJoCo's offscreen camera has its principal point at the image
centre, so :func:`camera_matrix` returns ``cx = (W - 1) / 2``, ``cy = (H - 1) / 2`` and
``fx = fy = (H / 2) / tan(fovy / 2)``.

The scene holds the part at the world origin (world frame = object frame), a pool of distractors
(primitive shapes and the other library parts) and occluders, all in geom group 3 so that a second
segmentation pass without them gives the part's full (unoccluded) silhouette and hence the
occluded fraction. Randomised per sample (a pure function of ``(seed, index)``):

- camera: the part's centre at a depth of 0.1-0.45 m, seen from any direction of the upper
  hemisphere, in-plane rotation uniform, anywhere in the inner 70 % of the image;
- part colour and material (specular, shininess, reflectance), 1-3 lights (position, colour,
  intensity), headlight, ambient;
- background: procedural textures (value noise, gradients, stripes, checkers, rectangles)
  composited where no geom is hit; 0-6 distractors in view, drawn from six primitives and the
  built-in parts other than the part itself (:func:`distractor_parts`: four for a built-in
  part, five for a user's);
- occluders covering up to ``max_occlusion`` of the part (with probability ``p_occlude``);
- blur, Gaussian noise, colour jitter (brightness, contrast, saturation, hue).
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

from jaxvs import _checks, objects

__all__ = ["RenderConfig", "Sample", "MocapCamera", "Renderer", "camera_matrix", "distractor_parts",
           "sample_pose"]  # fmt: skip

os.environ.setdefault("MUJOCO_GL", "egl")


def _gl_backend() -> None:
    """MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when it is first imported. Where it
    was imported before this module set the variable (``jaxvs.edges.model`` and ``jaxvs.worlds``
    import it) it took GLFW, which needs a display: take EGL then, as this module's default."""
    import sys

    if "mujoco" not in sys.modules or os.environ.get("MUJOCO_GL") != "egl":
        return
    from mujoco.rendering.classic import gl_context

    if getattr(gl_context, "_MUJOCO_GL", "egl") not in ("egl", "osmesa"):
        from mujoco.egl import GLContext

        gl_context.GLContext = GLContext
        gl_context._MUJOCO_GL = "egl"


_N_PRIM = 6  # primitive distractors in the pool
_N_OCC = 2  # occluders
_PRIM_TYPES = ("box", "sphere", "capsule", "cylinder", "ellipsoid", "box")
_GROUP = 3  # geom group of distractors and occluders
_FAR = np.array([0.0, 0.0, -1000.0])  # where hidden mocap bodies go


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Static rendering settings.

    Attributes:
      height, width: image size, pixels.
      fovy: vertical field of view, degrees (42.6 gives fy = 307.5 at 240 rows, a RealSense
        D435 colour camera at half resolution).
      distance: (min, max) depth of the part's bounding-box centre in the camera frame, m.
      p_occlude: probability that a sample gets occluders.
      max_occlusion: largest occluded fraction of the part's silhouette.
      max_distractors: up to this many distractors in view.
      augment: background textures, lights, noise, blur and colour jitter (False: plain grey
        background, one fixed light, no post-processing; for tests).
    """

    height: int = 240
    width: int = 320
    fovy: float = 42.6
    distance: tuple[float, float] = (0.1, 0.45)
    p_occlude: float = 0.4
    max_occlusion: float = 0.5
    max_distractors: int = 6
    augment: bool = True

    def __post_init__(self):
        _checks.integer(self.height, "height", 1)
        _checks.integer(self.width, "width", 1)
        _checks.real(self.fovy, "fovy", 0.0, 180.0, lo_open=True, hi_open=True)
        d = self.distance
        if not isinstance(d, tuple) or len(d) != 2:
            raise ValueError(f"distance must be a (min, max) tuple, m, got {d!r}")
        _checks.real(d[0], "distance[0]", 0.0, lo_open=True)
        _checks.real(d[1], "distance[1]", d[0])
        _checks.real(self.p_occlude, "p_occlude", 0.0, 1.0)
        _checks.real(self.max_occlusion, "max_occlusion", 0.0, 1.0)
        _checks.integer(self.max_distractors, "max_distractors", 0)
        if not isinstance(self.augment, bool | np.bool_):
            raise ValueError(f"augment must be True or False, got {self.augment!r}")

    @classmethod
    def from_dict(cls, d: dict) -> RenderConfig:
        """The configuration a dataset's ``meta["render"]`` or a weights file's
        ``info["render"]`` records (JSON: ``distance`` a list)."""
        return cls(**{**d, "distance": tuple(d["distance"])})


DEFAULT = RenderConfig()


@dataclasses.dataclass(frozen=True)
class Sample:
    """One render.

    Attributes:
      rgb: (H, W, 3) uint8.
      mask: (H, W) bool, visible pixels of the part.
      keypoints: (N, 2) float32, projections ``(u, v)`` of the model keypoints (also occluded or
        outside the image ones).
      T_co: (4, 4) float64 pose.
      occlusion: fraction of the part's silhouette hidden by occluders or distractors.
    """

    rgb: np.ndarray
    mask: np.ndarray
    keypoints: np.ndarray
    T_co: np.ndarray
    occlusion: float


def camera_matrix(cfg: RenderConfig) -> np.ndarray:
    """The (3, 3) intrinsics ``K`` of the MuJoCo camera for ``cfg`` (see the module docstring)."""
    f = 0.5 * cfg.height / math.tan(math.radians(cfg.fovy) / 2)
    return np.array([[f, 0.0, (cfg.width - 1) / 2], [0.0, f, (cfg.height - 1) / 2], [0, 0, 1.0]])


def _project(K: np.ndarray, T_co: np.ndarray, X_o: np.ndarray) -> np.ndarray:
    p = X_o @ T_co[:3, :3].T + T_co[:3, 3]
    z = np.maximum(p[:, 2], 1e-9)
    return np.stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]], axis=-1)


def _look_at(position: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """``T_wc`` (OpenCV camera axes) of a camera at ``position`` looking at ``target``."""
    z = target - position
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = position
    return T


def sample_pose(
    rng: np.random.Generator, model: objects.ObjectModel, cfg: RenderConfig
) -> np.ndarray:
    """A random ``T_co`` (4, 4) of the servoing workspace with the part's centre in view."""
    K = camera_matrix(cfg)
    centre = np.asarray(model.keypoints[-1], np.float64)
    for _ in range(100):
        d = rng.uniform(*cfg.distance)
        w = rng.normal(size=3)
        w[2] = abs(w[2]) + 0.05  # upper hemisphere, avoid exactly grazing views
        w /= np.linalg.norm(w)
        T_wc = _look_at(centre + d * w, centre, rng.uniform(0, 2 * np.pi))
        # Shift the part off-centre: move the camera in its image plane.
        half = np.array([cfg.width, cfg.height]) / 2 * 0.7
        off = rng.uniform(-1, 1, size=2) * half / K[0, 0] * d
        T_wc[:3, 3] -= T_wc[:3, :3] @ np.array([off[0], off[1], 0.0])
        T_co = np.linalg.inv(T_wc)
        uv = _project(K, T_co, centre[None])[0]
        if 0 <= uv[0] < cfg.width and 0 <= uv[1] < cfg.height:
            return T_co
    raise RuntimeError("could not sample a pose with the part in view")  # pragma: no cover


def _mat_to_quat(R: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).ravel())
    return q


def distractor_parts(model: objects.ObjectModel) -> list[str]:
    """The built-in parts a scene of ``model`` holds as distractors: all but ``model`` itself
    (four for a built-in part, all five for a user's part)."""
    return [n for n in objects.names() if n != model.name]


def _scene_xml(model: objects.ObjectModel, cfg: RenderConfig) -> str:
    others = [objects.get(n) for n in distractor_parts(model)]
    assets = [model.mjcf_asset()] + [o.mjcf_asset() for o in others]
    assets.append('<material name="kp_obj_mat"/>')
    assets.append('<material name="kp_dis_mat"/>')
    body = model.mjcf_body()
    dis = []
    for i, o in enumerate(others):
        dis.append(
            f'<body name="kp_mesh{i}" mocap="true" pos="0 0 -1000"><geom type="mesh" '
            f'mesh="{o.name}_mesh" group="{_GROUP}" contype="0" conaffinity="0"/></body>'
        )
    for i, t in enumerate(_PRIM_TYPES):
        dis.append(
            f'<body name="kp_prim{i}" mocap="true" pos="0 0 -1000"><geom type="{t}" '
            f'size="0.01 0.01 0.01" group="{_GROUP}" contype="0" conaffinity="0"/></body>'
        )
    for i in range(_N_OCC):
        t = ("box", "capsule")[i % 2]
        dis.append(
            f'<body name="kp_occ{i}" mocap="true" pos="0 0 -1000"><geom type="{t}" '
            f'size="0.01 0.01 0.01" group="{_GROUP}" contype="0" conaffinity="0"/></body>'
        )
    lights = "".join(
        f'<light name="kp_light{i}" pos="0 0 1" dir="0 0 -1" directional="false"/>'
        for i in range(3)
    )
    return (
        f'<mujoco model="kp_scene"><statistic extent="1" center="0 0 0"/>'
        f'<visual><map znear="0.005" zfar="20"/><quality shadowsize="0"/>'
        f'<global offwidth="{max(cfg.width, 640)}" offheight="{max(cfg.height, 480)}" '
        f'fovy="{cfg.fovy}"/></visual>'
        f"<asset>{''.join(assets)}</asset><worldbody>{lights}{body}"
        f'<body name="kp_cam" mocap="true"><camera name="kp_cam" fovy="{cfg.fovy}"/></body>'
        f"{''.join(dis)}</worldbody></mujoco>"
    )


def _hsv_jitter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    import cv2

    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-8, 8)) % 180
    hsv[..., 1] *= rng.uniform(0.7, 1.3)
    return cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB)


def _background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A procedural (h, w, 3) float32 texture in [0, 1]."""
    import cv2

    kind = rng.integers(5)
    c0, c1 = rng.uniform(0, 1, 3), rng.uniform(0, 1, 3)
    if kind == 0:  # value noise, a few octaves
        img = np.zeros((h, w, 3), np.float32)
        for octave in range(rng.integers(1, 4) + 1):
            n = 2 ** (octave + rng.integers(1, 4))
            g = rng.uniform(0, 1, (n, n, 3)).astype(np.float32)
            img += cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC) / 2**octave
        img -= img.min()
        return img / max(float(img.max()), 1e-6)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    a = rng.uniform(0, np.pi)
    s = (np.cos(a) * xx + np.sin(a) * yy) / max(h, w)
    if kind == 1:  # gradient
        t = (s - s.min()) / max(float(np.ptp(s)), 1e-6)
    elif kind == 2:  # stripes
        t = 0.5 + 0.5 * np.sign(np.sin(s * rng.uniform(5, 60)))
    elif kind == 3:  # checkers
        p = rng.uniform(8, 60)
        t = ((xx // p + yy // p) % 2).astype(np.float32)
    else:  # random rectangles on a flat colour
        t = np.zeros((h, w), np.float32)
        for _ in range(rng.integers(3, 12)):
            x0, y0 = rng.integers(0, w), rng.integers(0, h)
            t[y0 : y0 + rng.integers(5, h), x0 : x0 + rng.integers(5, w)] = rng.uniform()
    return (c0 * (1 - t[..., None]) + c1 * t[..., None]).astype(np.float32)


class MocapCamera:
    """What every scene renderer here shares: an offscreen OpenGL context ``self.gl`` (freed by
    :meth:`close` or a ``with`` block) and a camera on the mocap body ``self.cam_mocap`` of
    ``self.d``, placed by :meth:`_set_camera` at an OpenCV-axes pose ``T_co``."""

    gl = None

    def close(self) -> None:
        """Free the OpenGL context."""
        if self.gl is not None:
            self.gl.close()
            self.gl = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _set_camera(self, T_co: np.ndarray) -> None:
        T_wc = np.linalg.inv(np.asarray(T_co, np.float64))
        R_mj = T_wc[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # MuJoCo cameras look along -z, y up
        self.d.mocap_pos[self.cam_mocap] = T_wc[:3, 3]
        self.d.mocap_quat[self.cam_mocap] = _mat_to_quat(R_mj)


class Renderer(MocapCamera):
    """Renders randomised samples of one part; holds a MuJoCo model and an offscreen context.

    ``Renderer(model, cfg).sample(seed, index)`` is deterministic: the same ``(seed, index)``
    gives the same sample in any process and in any order.
    """

    def __init__(self, model: objects.ObjectModel | str, cfg: RenderConfig | None = None):
        import mujoco

        self.model = objects.get(model) if isinstance(model, str) else model
        self.cfg = RenderConfig() if cfg is None else cfg
        self.K = camera_matrix(self.cfg)
        self.m = mujoco.MjModel.from_xml_string(_scene_xml(self.model, self.cfg))
        self.d = mujoco.MjData(self.m)
        self._mj = mujoco
        _gl_backend()
        self.gl = mujoco.Renderer(self.m, self.cfg.height, self.cfg.width)
        self.obj_geom = mujoco.mj_name2id(
            self.m, mujoco.mjtObj.mjOBJ_GEOM, f"{self.model.name}_geom"
        )
        mat = lambda n: mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_MATERIAL, n)  # noqa: E731
        self.obj_mat, self.dis_mat = mat("kp_obj_mat"), mat("kp_dis_mat")
        self.m.geom_matid[self.obj_geom] = self.obj_mat
        body = lambda n: mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
        mocap = lambda n: int(self.m.body_mocapid[body(n)])  # noqa: E731
        self.cam_mocap = mocap("kp_cam")
        n_parts = len(distractor_parts(self.model))  # every one the scene holds is placed
        self.mesh_mocap = [mocap(f"kp_mesh{i}") for i in range(n_parts)]
        self.prim_mocap = [mocap(f"kp_prim{i}") for i in range(_N_PRIM)]
        self.occ_mocap = [mocap(f"kp_occ{i}") for i in range(_N_OCC)]
        geom_of = lambda n: int(self.m.body_geomadr[body(n)])  # noqa: E731
        self.prim_geom = [geom_of(f"kp_prim{i}") for i in range(_N_PRIM)]
        self.occ_geom = [geom_of(f"kp_occ{i}") for i in range(_N_OCC)]
        self.mesh_geom = [geom_of(f"kp_mesh{i}") for i in range(len(self.mesh_mocap))]
        self.opt_all = mujoco.MjvOption()
        self.opt_all.geomgroup[_GROUP] = 1  # groups 3-5 are hidden by default
        self.opt_part = mujoco.MjvOption()
        self.opt_part.geomgroup[_GROUP] = 0
        self.cam_id = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_CAMERA, "kp_cam")
        self._mesh_pts = np.asarray(self.model.mesh.vertices, np.float64)

    # -- scene randomisation -------------------------------------------------------------

    def _hide_all(self) -> None:
        for i in self.mesh_mocap + self.prim_mocap + self.occ_mocap:
            self.d.mocap_pos[i] = _FAR

    def _place(self, mocap: int, pos: np.ndarray, rng: np.random.Generator) -> None:
        q = rng.normal(size=4)
        self.d.mocap_pos[mocap] = pos
        self.d.mocap_quat[mocap] = q / np.linalg.norm(q)

    def _randomise_look(self, rng: np.random.Generator) -> None:
        m, aug = self.m, self.cfg.augment
        rgb = rng.uniform(0.05, 1.0, 3) if aug else np.array([0.75, 0.75, 0.72])
        m.geom_rgba[self.obj_geom] = [*rgb, 1.0]
        m.mat_rgba[self.obj_mat] = [*rgb, 1.0]
        m.mat_specular[self.obj_mat] = rng.uniform(0, 1) if aug else 0.5
        m.mat_shininess[self.obj_mat] = rng.uniform(0, 1) if aug else 0.5
        m.mat_reflectance[self.obj_mat] = 0.0
        n_lights = rng.integers(1, 4) if aug else 1
        for i in range(3):
            m.light_active[i] = i < n_lights
            d = rng.normal(size=3)
            d[2] = abs(d[2]) + 0.3
            pos = d / np.linalg.norm(d) * rng.uniform(0.3, 2.0) if aug else np.array([0, 0, 1.0])
            m.light_pos[i] = pos
            m.light_dir[i] = -pos / np.linalg.norm(pos)
            m.light_diffuse[i] = rng.uniform(0.2, 0.9, 3) if aug else 0.7
            m.light_specular[i] = rng.uniform(0.0, 0.5, 3) if aug else 0.3
            m.light_ambient[i] = 0.0
        hl = m.vis.headlight
        hl.ambient[:] = rng.uniform(0.05, 0.4) if aug else 0.2
        hl.diffuse[:] = rng.uniform(0.0, 0.6) if aug else 0.4
        hl.specular[:] = rng.uniform(0.0, 0.3) if aug else 0.1
        for g in self.prim_geom + self.occ_geom + self.mesh_geom:
            m.geom_rgba[g] = [*rng.uniform(0.0, 1.0, 3), 1.0]

    def _ray_point(self, T_co: np.ndarray, uv: np.ndarray, depth: float) -> np.ndarray:
        """World point at ``depth`` (m) along the ray through pixel ``uv``."""
        xy = (uv - self.K[:2, 2]) / np.diag(self.K)[:2]
        T_wc = np.linalg.inv(T_co)
        return T_wc[:3, :3] @ (np.array([xy[0], xy[1], 1.0]) * depth) + T_wc[:3, 3]

    def _place_distractors(self, rng, T_co, depth) -> None:
        n = rng.integers(0, self.cfg.max_distractors + 1) if self.cfg.augment else 0
        pool = self.prim_mocap + self.mesh_mocap
        for k in rng.permutation(len(pool))[:n]:
            uv = rng.uniform([0, 0], [self.cfg.width, self.cfg.height])
            self._place(pool[k], self._ray_point(T_co, uv, depth * rng.uniform(0.6, 2.5)), rng)
        for g in self.prim_geom:
            self.m.geom_size[g] = rng.uniform(0.004, 0.03, 3) * (depth / 0.25)

    def _place_occluders(self, rng, T_co, depth, uv_centre, size_px) -> None:
        for i, (mocap, g) in enumerate(zip(self.occ_mocap, self.occ_geom, strict=True)):
            if i > 0 and rng.uniform() < 0.5:
                continue
            dist = depth * rng.uniform(0.35, 0.85)
            r = size_px * rng.uniform(0.3, 0.9)
            a = rng.uniform(0, 2 * np.pi)
            uv = uv_centre + r * np.array([np.cos(a), np.sin(a)])
            self._place(mocap, self._ray_point(T_co, uv, dist), rng)
            extent = size_px / self.K[0, 0] * dist  # the part's image size at that depth, m
            self.m.geom_size[g] = rng.uniform(0.15, 0.45, 3) * extent

    # -- rendering -----------------------------------------------------------------------

    def _render(self, segmentation: bool, opt) -> np.ndarray:
        mj = self._mj
        mj.mj_forward(self.m, self.d)
        if segmentation:
            self.gl.enable_segmentation_rendering()
        else:
            self.gl.disable_segmentation_rendering()
        self.gl.update_scene(self.d, camera=self.cam_id, scene_option=opt)
        return self.gl.render()

    def _part_mask(self, opt) -> np.ndarray:
        seg = self._render(True, opt)
        return (seg[..., 0] == self.obj_geom) & (seg[..., 1] == int(self._mj.mjtObj.mjOBJ_GEOM))

    def sample(self, seed: int, index: int, occlude: bool | None = None) -> Sample:
        """The sample ``index`` of the dataset ``seed``.

        ``occlude`` forces occluders on (True) or off (False); by default they appear with
        probability ``cfg.p_occlude``.
        """
        rng = np.random.default_rng([int(seed), int(index), 0x6B70])
        cfg = self.cfg
        T_co = sample_pose(rng, self.model, cfg)
        self._set_camera(T_co)
        self._hide_all()
        self._randomise_look(rng)
        depth = float(T_co[2, 3] + T_co[2, :3] @ self.model.keypoints[-1])
        self._place_distractors(rng, T_co, depth)
        full = self._part_mask(self.opt_part)
        want_occ = (rng.uniform() < cfg.p_occlude) if occlude is None else occlude
        if want_occ and full.any():
            ys, xs = np.nonzero(full)
            uv_c = np.array([xs.mean(), ys.mean()])
            size_px = 0.5 * max(np.ptp(xs), np.ptp(ys), 4)
            self._place_occluders(rng, T_co, depth, uv_c, size_px)
        visible = self._part_mask(self.opt_all)
        occ = 1.0 - visible.sum() / max(int(full.sum()), 1)
        for _ in range(4):  # pull occluders back until at most max_occlusion is hidden
            if occ <= cfg.max_occlusion:
                break
            for g in self.occ_geom:
                self.m.geom_size[g] *= 0.6
            visible = self._part_mask(self.opt_all)
            occ = 1.0 - visible.sum() / max(int(full.sum()), 1)
        if occ > cfg.max_occlusion:  # still too much (a distractor, say): drop all occluders
            for mocap in self.occ_mocap:
                self.d.mocap_pos[mocap] = _FAR
            visible = self._part_mask(self.opt_all)
            occ = 1.0 - visible.sum() / max(int(full.sum()), 1)
        seg = self._render(True, self.opt_all)
        img = self._render(False, self.opt_all)
        rgb = self._post(rng, img, seg[..., 0] < 0)
        kp = _project(self.K, T_co, np.asarray(self.model.keypoints, np.float64))
        return Sample(rgb, visible, kp.astype(np.float32), T_co, float(occ))

    def _post(self, rng, img: np.ndarray, empty: np.ndarray) -> np.ndarray:
        import cv2

        h, w = empty.shape
        x = img.astype(np.float32) / 255.0
        bg = _background(rng, h, w) if self.cfg.augment else np.full((h, w, 3), 0.5, np.float32)
        x = np.where(empty[..., None], bg, x)
        if not self.cfg.augment:
            return (x * 255 + 0.5).astype(np.uint8)
        if rng.uniform() < 0.5:
            x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, 1.5))
        x = (x - 0.5) * rng.uniform(0.7, 1.3) + 0.5 + rng.uniform(-0.15, 0.15)
        x = x + rng.normal(0, rng.uniform(0, 0.04), x.shape).astype(np.float32)
        x = (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)
        return _hsv_jitter(x, rng)
