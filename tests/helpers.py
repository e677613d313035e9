"""Shared fixtures and checks of the tests: a RealSense-like camera, a small object, a pose;
NumPy references; the strategies and the per-function table of the Lie-group and camera
specifications; experiment, ViSP and server helpers.

The fixtures and references are plain NumPy (float64) so that tests choose the dtype they feed
to ``jaxvs``.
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
    """The cross-product matrix ``w^`` (3, 3) of ``w`` (3,)."""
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


def half_turn(u) -> np.ndarray:
    """The rotation by pi about the axis ``u`` (3,), built without ``exp``: ``2 u u^T - I``."""
    u = np.asarray(u, np.float64) / np.linalg.norm(u)
    return 2.0 * np.outer(u, u) - np.eye(3)


def rodrigues_ref(phi) -> np.ndarray:
    """``exp(phi^)`` (3, 3) of ``phi`` (3,) in NumPy float64 with cancellation-free
    coefficients (exact to a few ulps)."""
    phi = np.asarray(phi, np.float64)
    t = np.linalg.norm(phi)
    if t == 0.0:
        return np.eye(3)
    W = hat(phi)
    return np.eye(3) + np.sin(t) / t * W + 2.0 * (np.sin(t / 2) / t) ** 2 * W @ W


def assert_close(actual, expected, atol=0.0, *, rtol=0.0) -> None:
    """``|actual - expected| <= atol + rtol |expected|`` elementwise (exact equality by default);
    the shapes must agree."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    assert actual.shape == expected.shape, (actual.shape, expected.shape)
    np.testing.assert_allclose(actual, expected, rtol=rtol, atol=atol)


# Rotation angles where jaxvs.so3 changes branch or is numerically delicate: 0 and tiny, both
# sides of the Taylor-series switch (0.3 rad in float64, 1 rad in float32), near and at pi, a
# full turn.
SPECIAL_ANGLES = [0.0, 1e-12, 1e-9, 1e-6, 1e-3, 0.1, 0.2999, 0.3, 0.3001, 0.999, 1.0, 1.001, 2.0]
SPECIAL_ANGLES += [np.pi - 1e-3, np.pi - 1e-6, np.pi, 2 * np.pi]


def unit_axes():
    """Hypothesis strategy: unit vectors (3,) float64."""
    from hypothesis import strategies as st
    from hypothesis.extra import numpy as hnp

    return (
        hnp.arrays(np.float64, 3, elements=st.floats(-1.0, 1.0, allow_subnormal=False))
        .filter(lambda a: np.linalg.norm(a) > 0.1)
        .map(lambda a: a / np.linalg.norm(a))
    )


def angles(max_angle: float = 3.0):
    """Hypothesis strategy: angles in ``[0, max_angle]`` (rad), rich in :data:`SPECIAL_ANGLES`."""
    from hypothesis import strategies as st

    specials = [a for a in SPECIAL_ANGLES if a <= max_angle] + [max_angle]
    return st.one_of(st.sampled_from(specials), st.floats(0.0, max_angle))


class FunctionTable:
    """Each public function of a module under test with a factory of its ``i``-th argument
    tuple, jitted once per function (one compile per argument shape and dtype), and the checks
    every such function meets: jit equals eager, vmap equals a loop over items, leading batch
    dimensions, output dtypes.

    ``cases``: ``{name: (fn, make)}`` or ``{name: (fn, make, batched)}``, ``make(i)`` the
    ``i``-th argument tuple and ``batched`` which arguments take leading batch dimensions
    (default: all; those that do not are item 0's for every item). Outputs may be pytrees: the
    checks compare them leaf by leaf, shapes included."""

    def __init__(self, cases: dict):
        import jax

        self.cases = cases
        self.jitted = {name: jax.jit(case[0]) for name, case in cases.items()}

    def items(self, name: str, n: int) -> list[tuple]:
        """The argument tuples of items ``0 .. n - 1``."""
        return [self.cases[name][1](i) for i in range(n)]

    def batched(self, name: str) -> tuple[bool, ...]:
        """Per argument of ``name``, whether it takes leading batch dimensions."""
        case = self.cases[name]
        return tuple(case[2]) if len(case) > 2 else (True,) * len(case[1](0))

    def loop(self, name: str, items) -> list[np.ndarray]:
        """The jitted function on each item, its output leaves stacked over the items."""
        per_item = [_leaves(self.jitted[name](*args)) for args in items]
        return [np.stack(leaf) for leaf in zip(*per_item, strict=True)]

    def assert_jit_matches_eager(self, name: str, n: int, **tol) -> None:
        for args in self.items(name, n):
            _assert_leaves_close(self.jitted[name](*args), self.cases[name][0](*args), **tol)

    def assert_vmap_matches_loop(self, name: str, n: int, **tol) -> None:
        import jax

        items = self.items(name, n)
        stacked = [np.stack(a) for a in zip(*items, strict=True)]
        out = jax.jit(jax.vmap(self.cases[name][0]))(*stacked)
        _assert_leaves_close(out, self.loop(name, items), **tol)

    def assert_leading_batch_dims(self, name: str, shape=(2, 3), **tol) -> None:
        """Items ``0 .. prod(shape) - 1`` stacked into arguments of leading dimensions
        ``shape`` (the arguments that take them) give each item's output at its index."""
        make, batched = self.cases[name][1], self.batched(name)
        first = make(0)
        items = [
            tuple(a if b else a0 for a, a0, b in zip(make(i), first, batched, strict=True))
            for i in range(int(np.prod(shape)))
        ]
        args = [
            np.stack(a).reshape(tuple(shape) + np.shape(a[0])) if b else a[0]
            for a, b in zip(zip(*items, strict=True), batched, strict=True)
        ]
        out = _leaves(self.jitted[name](*args))
        expected = self.loop(name, items)
        assert [o.shape for o in out] == [tuple(shape) + e.shape[1:] for e in expected]
        _assert_leaves_close([o.reshape(e.shape) for o, e in zip(out, expected, strict=True)],
                             expected, **tol)  # fmt: skip

    def output_dtypes(self, name: str, dtype) -> list:
        """The dtypes of the output leaves for item 3's arguments cast to ``dtype`` (traced,
        not compiled: output dtypes are fixed at trace time)."""
        import jax

        fn, make = self.cases[name][:2]
        out = jax.eval_shape(fn, *(np.asarray(a, dtype) for a in make(3)))
        return [leaf.dtype for leaf in jax.tree.leaves(out)]


def _leaves(out) -> list[np.ndarray]:
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(out)]


def _assert_leaves_close(actual, expected, **tol) -> None:
    actual, expected = _leaves(actual), _leaves(expected)
    assert len(actual) == len(expected)
    for a, e in zip(actual, expected, strict=True):
        assert_close(a, e, **tol)


def assert_wilson_interval(ci, successes: int, trials: int, confidence: float = 0.95) -> None:
    """``ci = [low, high]`` is the Wilson score interval of ``successes`` of ``trials`` at
    ``confidence``, checked by its definition rather than its closed form: each bound ``b``
    strictly inside (0, 1) solves ``n (k/n - b)^2 = z^2 b (1 - b)``, with ``low = 0`` exactly
    at ``k = 0`` and ``high = 1`` exactly at ``k = n``."""
    from statistics import NormalDist

    import pytest

    assert trials > 0 and 0 <= successes <= trials
    z = NormalDist().inv_cdf(0.5 + 0.5 * confidence)
    k, n = successes, trials
    low, high = ci
    assert 0.0 <= low < k / n < high <= 1.0 or (k in (0, n) and low < high)
    assert (low == 0.0) == (k == 0) and (high == 1.0) == (k == n), (ci, k, n)
    for b in (low, high):
        if 0.0 < b < 1.0:
            assert n * (k / n - b) ** 2 == pytest.approx(z * z * b * (1 - b), rel=1e-9), (ci, k, n)


def assert_rate(entry: dict, trials: int) -> None:
    """A :func:`jaxvs.metrics.summarize` entry of ``trials`` trials: its SR is its successes
    over its trials, with the 95 % Wilson interval of those counts."""
    assert entry["n_trials"] == trials
    assert entry["sr"] == entry["n_success"] / trials
    assert_wilson_interval(entry["sr_ci"], entry["n_success"], trials)


def assert_picture(path, min_size=(100, 100)) -> None:
    """``path`` is an image (PNG) of at least ``min_size`` (height, width) pixels with something
    drawn on it (not one flat colour)."""
    import matplotlib.image

    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[0] >= min_size[0] and img.shape[1] >= min_size[1], img.shape
    assert img[..., :3].std() > 0.05  # a picture, not a blank canvas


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
