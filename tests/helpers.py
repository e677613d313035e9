"""Shared fixtures for the filter and control tests: a RealSense-like camera, a small object, a pose.

Everything here is plain NumPy (float64) so that tests choose the dtype they feed to ``jaxvs``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# Intel RealSense D435 colour stream at 640x480 (approximately).
WIDTH, HEIGHT = 640, 480
K = np.array([[615.0, 0.0, 320.0], [0.0, 615.0, 240.0], [0.0, 0.0, 1.0]])

# Nine model keypoints of a 5 x 4 x 3 cm box: its centre and eight corners (non-coplanar), metres.
X_O = np.array(
    [
        [0.0, 0.0, 0.0],
        [0.025, 0.02, 0.015],
        [-0.025, 0.02, 0.015],
        [0.025, -0.02, 0.015],
        [-0.025, -0.02, 0.015],
        [0.025, 0.02, -0.015],
        [-0.025, 0.02, -0.015],
        [0.025, -0.02, -0.015],
        [-0.025, -0.02, -0.015],
    ]
)
N_KP = X_O.shape[0]

# The object about 0.3 m in front of the camera, slightly off-axis and tilted.
ROTVEC_CO = np.array([0.3, -0.2, 0.4])
T_CO = np.eye(4)
T_CO[:3, :3] = Rotation.from_rotvec(ROTVEC_CO).as_matrix()
T_CO[:3, 3] = [0.01, -0.008, 0.3]

# The desired object pose in the desired camera frame (about 0.15 m above the object).
T_CDO = np.eye(4)
T_CDO[:3, :3] = Rotation.from_rotvec([0.05, 0.1, -0.2]).as_matrix()
T_CDO[:3, 3] = [0.0, 0.005, 0.15]


def rot(rotvec) -> np.ndarray:
    """Rotation matrix of an axis-angle vector (SciPy, independent of ``jaxvs.so3``)."""
    return Rotation.from_rotvec(np.asarray(rotvec, dtype=float)).as_matrix()


def rotvec(C) -> np.ndarray:
    """Axis-angle vector ``theta u`` of a rotation matrix (SciPy)."""
    return Rotation.from_matrix(np.asarray(C, dtype=float)).as_rotvec()


def hat(w) -> np.ndarray:
    w = np.asarray(w, dtype=float)
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def pose(C, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = C
    T[:3, 3] = t
    return T


def random_spd(
    rng: np.random.Generator, n: int, cond: float = 100.0, scale: float = 1.0
) -> np.ndarray:
    """A random symmetric positive definite ``n x n`` matrix with condition number ``cond``."""
    A = rng.standard_normal((n, n))
    U, _ = np.linalg.qr(A)
    eig = scale * np.geomspace(1.0, 1.0 / cond, n)
    S = (U * eig) @ U.T
    return 0.5 * (S + S.T)


def pixel_covariances(
    rng: np.random.Generator, n: int, lo: float = 0.5, hi: float = 2.0
) -> np.ndarray:
    """``n`` random anisotropic 2x2 pixel covariances, standard deviations in ``[lo, hi]`` px."""
    sd = rng.uniform(lo, hi, (n, 2))
    ang = rng.uniform(0.0, np.pi, n)
    c, s = np.cos(ang), np.sin(ang)
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    return (R * (sd**2)[:, None, :]) @ np.swapaxes(R, -1, -2)


def prior_covariance(sd_t: float = 0.005, sd_r: float = 0.03) -> np.ndarray:
    """A diagonal 6x6 prior over ``[dt, dphi]`` (m, rad standard deviations)."""
    return np.diag([sd_t**2] * 3 + [sd_r**2] * 3)


def project(K_, T, X) -> np.ndarray:
    """Pixels of the model points ``X`` (N, 3) seen with pose ``T`` (NumPy reference)."""
    p = X @ T[:3, :3].T + T[:3, 3]
    uv = p[:, :2] / p[:, 2:3]
    return uv @ K_[:2, :2].T + K_[:2, 2]


def perturb(T, dx) -> np.ndarray:
    """Left perturbation of a pose by ``dx = [dt, dphi]``: ``(t + dt, exp(dphi^) C)``."""
    dx = np.asarray(dx, dtype=float)
    return pose(rot(dx[3:]) @ T[:3, :3], T[:3, 3] + dx[:3])


def pose_error(T_true, T_est) -> np.ndarray:
    """``[t_true - t, log(C_true C^T)]`` (NumPy/SciPy reference of ``ekf.error``)."""
    return np.concatenate([T_true[:3, 3] - T_est[:3, 3], rotvec(T_true[:3, :3] @ T_est[:3, :3].T)])


def block_diag(blocks) -> np.ndarray:
    blocks = np.asarray(blocks)
    n, m = blocks.shape[0], blocks.shape[1]
    out = np.zeros((n * m, n * m))
    for i in range(n):
        out[i * m : (i + 1) * m, i * m : (i + 1) * m] = blocks[i]
    return out


def run_experiment(module, tmp_path_factory, name: str, result: str):
    """``module.main(["--quick", "--out", tmp])`` of an experiment: ``(exit code, output folder,
    the parsed JSON file ``result`` it wrote there)``."""
    import json

    out = tmp_path_factory.mktemp(name)
    rc = module.main(["--quick", "--out", str(out)])
    return rc, out, json.loads((out / result).read_text())


def look_at_part(position, target=(0.0, 0.0, 0.01), roll=0.0) -> np.ndarray:
    """``T_co`` (4, 4) of a camera at ``position`` (m, object frame) looking at ``target``,
    rolled by ``roll`` (rad) about its axis (the servo scene's object frame is its world frame)."""
    from keypoint_net import render

    T_wc = render._look_at(np.asarray(position, float), np.asarray(target, float), roll)
    return np.linalg.inv(T_wc)


def render_servo_scene(part, T_co, cfg) -> np.ndarray:
    """(H, W, 3) uint8: the normal-condition servo scene of ``part`` (``keypoint_net.scene``:
    plain table, no occluders, sensor noise) seen at ``T_co`` with the render settings ``cfg``."""
    from keypoint_net import scene

    params = scene.SceneParams(
        occluder_centre=np.zeros((2, 3)), occluder_half=np.full((2, 3), 0.01),
        occluder_C=np.broadcast_to(np.eye(3), (2, 3, 3)).copy(),
        occluder_valid=np.zeros(2, bool), distractor=np.array([0.3, 0.3, 0.0]),
        adverse=False, seed=3,
    )  # fmt: skip
    with scene.ServoScene(part, cfg) as sc:
        return sc.render(T_co, 0, params)


def require_visp(packages, headers, tools, what: str) -> None:
    """Skip the calling test unless Debian's ViSP (its CMake package), ``headers`` and ``tools``
    are installed; with ``JAXVS_VISP=1``, ``apt-get install`` ``packages`` first (as root, under
    ``nice -n 10``). ``what`` names the build in the skip message."""
    import shutil
    from pathlib import Path

    def installed() -> bool:
        visp = any(Path("/usr/lib").glob("*/cmake/visp/VISPConfig.cmake"))
        have = all(shutil.which(t) for t in tools)
        return visp and have and all(Path(h).exists() for h in headers)

    if not installed():
        _apt_install(packages, "JAXVS_VISP", what)


def require_apt(packages, binaries, env_var: str, what: str) -> None:
    """Skip the calling test unless the programs ``binaries`` are on the PATH; with
    ``$env_var`` set to ``1``, ``apt-get install`` the Debian ``packages`` first (as root, under
    ``nice -n 10``, waiting for another install's dpkg lock). ``what`` names the test's need in
    the skip message. A program still missing after its install is a failure, not a skip."""
    import shutil

    import pytest

    if all(shutil.which(b) for b in binaries):
        return
    _apt_install(packages, env_var, what)
    missing = [b for b in binaries if shutil.which(b) is None]
    if missing:
        pytest.fail(f"apt-get installed {' '.join(packages)} but {missing} are not on the PATH")


def _apt_install(packages, env_var: str, what: str) -> None:
    """``apt-get install`` the Debian ``packages`` when ``$env_var`` is ``1`` (as root, under
    ``nice -n 10``, waiting for another install's dpkg lock); else, or where that cannot be,
    skip the calling test, ``what`` naming its need."""
    import os
    import shutil
    import subprocess

    import pytest

    names = " ".join(packages)
    if os.environ.get(env_var) != "1":
        pytest.skip(f"{what} needs {names} (not installed); set {env_var}=1 to apt-get install "
                    "them and run this test")  # fmt: skip
    if shutil.which("apt-get") is None:
        pytest.skip(f"{env_var}=1 but apt-get is not available to install {names}")
    if os.geteuid() != 0:
        pytest.skip(f"{env_var}=1 but installing {names} needs root")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    wait = ["-o", "DPkg::Lock::Timeout=600"]
    for cmd in (
        ["nice", "-n", "10", "apt-get", *wait, "update"],
        ["nice", "-n", "10", "apt-get", *wait, "install", "-y", "--no-install-recommends",
         *packages],
    ):  # fmt: skip
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1200)
        if out.returncode != 0:
            pytest.skip(f"{' '.join(cmd)} failed: {out.stderr[-500:]}")


def refuse_to_serve(monkeypatch) -> dict:
    """Replace ``jaxvs.bridge.Server`` by a stand-in that records the configuration ``jaxvs
    serve`` built (``seen["cfg"]``, its keyword arguments in ``seen["kw"]``) and refuses to
    start (an ``OSError``, which the command reports as one ``error:`` line): the command's
    parsing, without a server."""
    from jaxvs import bridge

    seen = {}

    class Refuse:
        def __init__(self, cfg, **kw):
            seen["cfg"], seen["kw"] = cfg, kw
            raise OSError("not started in this test")

    monkeypatch.setattr(bridge, "Server", Refuse)
    return seen
