"""The robot bridge over loopback: ``jaxvs serve`` in its own process, ``jaxvs.bridge.Client`` here.

One server process serves the whole module (its jit compile happens once); each test starts
from a ``reset`` so none depends on another's state.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from jaxvs import bridge

DT = 1.0 / 30.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(*args: str, bind: str | None = None, timeout: float = 240.0):
    """``jaxvs serve`` as a subprocess on a free port; returns (process, loopback endpoint) once
    it has compiled and bound. ``bind`` may hold ``PORT`` (e.g. ``tcp://0.0.0.0:PORT``)."""
    port = free_port()
    endpoint = f"tcp://127.0.0.1:{port}"
    bind = endpoint if bind is None else bind.replace("PORT", str(port))
    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxvs.cli", "serve", "--bind", bind, "--quiet", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.time() + timeout
    for line in proc.stdout:  # "listening on ..." is printed once compiled and bound
        if "listening on" in line or time.time() > deadline:
            break
    if proc.poll() is not None:
        raise RuntimeError(f"jaxvs serve exited with {proc.returncode}: {proc.stdout.read()}")
    return proc, endpoint


def stop_server(proc) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


@pytest.fixture(scope="module")
def server():
    proc, endpoint = start_server("--object", "gear", "--method", "ekf")
    yield proc, endpoint
    stop_server(proc)


@pytest.fixture(scope="module")
def client(server):
    with bridge.Client(server[1], timeout=5.0) as c:
        info = c.ping().raw
        c.model = np.asarray(info["keypoints"])
        c.config = info["config"]
        yield c


@pytest.fixture
def fresh(client):
    """The module's client after a reset (and the default configuration)."""
    assert client.configure(**DEFAULTS).ok
    assert client.reset().ok
    return client


DEFAULTS = dict(
    bridge.ServoConfig().to_json(),
)
DEFAULTS.pop("object")
DEFAULTS.pop("method")


class Camera:
    """A free-flying camera (the EKF's motion model, first order) looking at the object."""

    def __init__(self, client, T_co=None, noise_px=0.5, seed=0):
        self.X = client.model
        self.K = np.asarray(client.config["K"])
        self.T_cdo = np.asarray(client.config["T_cdo"])
        if T_co is None:
            T_co = np.eye(4)
            T_co[:3, :3] = Rotation.from_rotvec([0.25, -0.2, 0.35]).as_matrix() @ self.T_cdo[:3, :3]
            T_co[:3, 3] = [0.03, -0.02, 0.30]
        self.T_co = T_co
        self.noise = noise_px
        self.rng = np.random.default_rng(seed)

    def keypoints(self):
        p = self.X @ self.T_co[:3, :3].T + self.T_co[:3, 3]
        uv = p[:, :2] / p[:, 2:] * [self.K[0, 0], self.K[1, 1]] + [self.K[0, 2], self.K[1, 2]]
        return uv + self.rng.normal(0.0, self.noise, uv.shape)

    def covariances(self):
        return np.broadcast_to(np.eye(2) * max(self.noise, 0.3) ** 2, (len(self.X), 2, 2))

    def move(self, v, dt=DT):
        R = Rotation.from_rotvec(-np.asarray(v[3:]) * dt).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R @ self.T_co[:3, :3]
        T[:3, 3] = R @ self.T_co[:3, 3] - np.asarray(v[:3]) * dt
        self.T_co = T

    def errors(self):
        T_cdc = self.T_cdo @ np.linalg.inv(self.T_co)
        return np.linalg.norm(T_cdc[:3, 3]), Rotation.from_matrix(T_cdc[:3, :3]).magnitude()

    def send(self, client, **kw):
        return client.frame(self.keypoints(), self.covariances(), dt=DT, **kw)


def run_episode(client, cam, frames=360):
    replies = []
    for _ in range(frames):
        r = cam.send(client)
        replies.append(r)
        cam.move(r.velocity)
    return replies


def valid_frame(client, seq):
    cam = Camera(client, noise_px=0.0)
    return {
        "type": "frame",
        "seq": seq,
        "stamp": time.time(),
        "dt": DT,
        "keypoints": cam.keypoints().tolist(),
        "covariances": cam.covariances().tolist(),
    }


def assert_zero(reply):
    assert np.array_equal(reply.velocity, np.zeros(6)), reply.raw


# --------------------------------------------------------------------------------------------
# A whole episode


@pytest.fixture(scope="module")
def episode(client):
    client.configure(**DEFAULTS)
    client.reset()
    cam = Camera(client)
    e0 = cam.errors()
    replies = run_episode(client, cam)
    return cam, e0, replies


@pytest.mark.slow
def test_ping_answers_with_the_configuration_and_model(client):
    r = client.ping()
    assert r.ok and r.raw["protocol"] == bridge.PROTOCOL_VERSION
    assert np.asarray(r.raw["keypoints"]).shape == (9, 3)
    assert r.raw["config"]["object"] == "gear"


def test_episode_converges_to_the_desired_pose(episode):
    cam, (te0, re0), replies = episode
    te, re = cam.errors()
    assert te0 > 0.1 and re0 > 0.3
    assert te < 1e-3, f"final translation error {te * 1e3:.2f} mm"
    assert re < math.radians(0.5), f"final rotation error {math.degrees(re):.2f} deg"
    assert np.linalg.norm(replies[-1].velocity) < 2e-3


def test_episode_replies_are_ok_with_covariance_entropy_and_pose(episode):
    _, _, replies = episode
    assert all(r.status == "ok" for r in replies)
    r = replies[-1]
    assert r.covariance.shape == (6, 6) and np.allclose(r.covariance, r.covariance.T, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(r.covariance) > -1e-12)
    assert math.isfinite(r.entropy) and r.slowed is False
    assert r.pose.shape == (4, 4) and r.seq == len(replies) - 1


def test_every_command_respects_the_velocity_limits(episode):
    _, _, replies = episode
    v = np.array([r.velocity for r in replies])
    v_max = np.array(bridge.ServoConfig().v_max)
    assert np.all(np.abs(v) <= v_max * (1 + 1e-5))
    assert np.any(np.isclose(np.abs(v), v_max, rtol=1e-4)), "the limit was never reached"


def test_every_command_respects_the_acceleration_limits(episode):
    _, _, replies = episode
    v = np.array([np.zeros(6)] + [r.velocity for r in replies])
    a_max = np.array(bridge.ServoConfig().a_max)
    assert np.all(np.abs(np.diff(v, axis=0)) <= a_max * DT * (1 + 1e-4) + 1e-7)


def test_frames_do_not_recompile_the_controller(episode, client):
    compiled = client.ping().raw["compiled"]
    assert compiled == [
        {"object": "gear", "method": "ekf", "gate": 0.99, "init_robust": "cauchy",
         "covariance": "reported", "init": 1, "step": 1, "teach": 1}
    ]  # fmt: skip


def test_configure_with_the_same_object_does_not_recompile(fresh):
    assert fresh.configure(gain=0.5, v_max=[0.05] * 6).ok
    assert fresh.ping().raw["compiled"][0] == {
        "object": "gear",
        "method": "ekf",
        "gate": 0.99,
        "init_robust": "cauchy",
        "covariance": "reported",
        "init": 1,
        "step": 1,
        "teach": 1,
    }


def test_the_server_filter_is_jaxvs_evaluates_ekf_by_default():
    from jaxvs import evaluation

    cfg = bridge.ServoConfig()
    opts = evaluation.METHODS["ekf"][1]
    assert (cfg.gate, cfg.init_robust) == (opts["gate"], opts["init_robust"])


@pytest.mark.slow
def test_configure_gate_and_init_robust_compile_a_second_filter(fresh):
    assert fresh.configure(gate=None, init_robust="none").ok
    assert Camera(fresh).send(fresh).ok
    compiled = fresh.ping().raw["compiled"]
    assert {(c["gate"], c["init_robust"]) for c in compiled} >= {(None, "none")}
    assert fresh.configure(gate=0.99, init_robust="cauchy").ok


def _first_frame(client, z, Q):
    assert client.reset().ok
    return client.frame(z, Q, dt=DT)


@pytest.mark.slow
def test_isotropic_covariances_compile_their_own_program_and_weight_keypoints_equally(fresh):
    cam = Camera(fresh, noise_px=0.0)
    z = cam.keypoints()
    z[0] += 15.0  # one keypoint 15 px off ...
    Q = np.array(cam.covariances())
    Q[0] *= 400.0  # ... and reported 20x less certain, so the reported weights discount it
    s2 = np.trace(Q, axis1=1, axis2=2).mean() / 2  # the frame's mean eigenvalue
    Q_equal = np.broadcast_to(s2 * np.eye(2), Q.shape).copy()
    reported = _first_frame(fresh, z, Q)
    assert fresh.configure(covariance="isotropic").ok
    iso, equal = _first_frame(fresh, z, Q), _first_frame(fresh, z, Q_equal)
    assert reported.ok and iso.ok and equal.ok
    # The isotropic filter sees the frame's mean covariance, whatever the frame reports.
    np.testing.assert_allclose(iso.pose, equal.pose, atol=1e-6)
    np.testing.assert_allclose(iso.covariance, equal.covariance, rtol=1e-4, atol=1e-9)
    assert np.abs(iso.pose[:3, 3] - reported.pose[:3, 3]).max() > 1e-4  # weights differ
    compiled = fresh.ping().raw["compiled"]
    assert {c["covariance"] for c in compiled} >= {"reported", "isotropic"}
    assert fresh.configure(covariance="reported").ok


def test_entropy_above_the_threshold_slows_the_robot(fresh):
    fresh.configure(entropy_threshold=-1000.0, slow_factor=0.1)
    r = Camera(fresh).send(fresh)
    assert r.ok and r.slowed


# --------------------------------------------------------------------------------------------
# Stale and lost


def test_out_of_order_frame_is_stale_with_zero_velocity(fresh):
    cam = Camera(fresh)
    assert cam.send(fresh, seq=5).ok
    r = cam.send(fresh, seq=4)
    assert r.status == "stale" and "out of order" in r.error
    assert_zero(r)
    assert cam.send(fresh, seq=6).ok


def test_repeated_seq_is_stale(fresh):
    cam = Camera(fresh)
    assert cam.send(fresh, seq=3).ok
    r = cam.send(fresh, seq=3)
    assert r.status == "stale"
    assert_zero(r)


def test_frame_after_a_gap_is_stale_then_servo_resumes(fresh):
    cam = Camera(fresh)
    assert cam.send(fresh, seq=0).ok
    r = cam.send(fresh, seq=3)
    assert r.status == "stale" and "gap" in r.error
    assert_zero(r)
    assert cam.send(fresh, seq=4).ok


def test_frame_older_than_max_age_is_stale(fresh):
    cam = Camera(fresh)
    r = cam.send(fresh, seq=0, stamp=time.time() - 1.0)
    assert r.status == "stale" and "old" in r.error
    assert_zero(r)
    assert cam.send(fresh, seq=1).ok


def test_frame_stamped_before_the_previous_one_is_stale(fresh):
    cam = Camera(fresh)
    assert cam.send(fresh, seq=0).ok
    r = cam.send(fresh, seq=1, stamp=time.time() - 0.1)
    assert r.status == "stale" and "out of order" in r.error
    assert_zero(r)


def test_after_a_stop_the_command_ramps_up_within_the_acceleration_limit(fresh):
    cam = Camera(fresh)
    for seq in range(10):
        r = cam.send(fresh, seq=seq)
    assert np.abs(r.velocity).max() > 0.05
    cam.send(fresh, seq=9)  # stale: the robot is told to stop
    r = cam.send(fresh, seq=10)
    assert np.all(np.abs(r.velocity) <= np.array(bridge.ServoConfig().a_max) * DT * 1.0001)


def test_filter_is_lost_after_too_many_frames_without_keypoints(fresh):
    cam = Camera(fresh)
    n = len(fresh.model)
    assert cam.send(fresh).ok
    statuses = []
    for _ in range(20):
        r = fresh.frame(cam.keypoints(), mask=np.zeros(n, bool), dt=DT)
        statuses.append(r.status)
    assert statuses[: bridge.ServoConfig().lost_frames - 1] == ["ok"] * 14
    assert set(statuses[14:]) == {"lost"}
    assert_zero(r)


def test_lost_filter_stays_lost_while_keypoints_are_too_few(fresh):
    cam = Camera(fresh)
    fresh.configure(lost_frames=1)
    assert cam.send(fresh).ok
    mask = np.zeros(len(fresh.model), bool)
    mask[:3] = True  # three keypoints: not enough for PnP
    for _ in range(3):
        r = fresh.frame(cam.keypoints(), mask=mask, dt=DT)
        assert r.status == "lost"
        assert_zero(r)


def test_lost_filter_recovers_by_pnp_reinitialisation(fresh):
    cam = Camera(fresh)
    fresh.configure(lost_frames=1)
    assert cam.send(fresh).ok
    r = fresh.frame(cam.keypoints(), mask=np.zeros(len(fresh.model), bool), dt=DT)
    assert r.status == "lost"
    r = cam.send(fresh)
    assert r.ok and np.abs(r.velocity).max() > 0


def _outlier_frame(cam):
    uv = cam.keypoints()
    uv[2] += [150.0, -120.0]  # one gross outlier among the keypoints, nominal covariance
    return uv


def test_a_robust_reinitialisation_accepts_a_frame_with_one_gross_outlier(fresh):
    cam = Camera(fresh)
    fresh.configure(lost_frames=1)
    r = fresh.frame(_outlier_frame(cam), cam.covariances(), dt=DT)
    assert r.ok and np.abs(r.velocity).max() > 0
    assert np.allclose(r.pose[:3, 3], cam.T_co[:3, 3], atol=0.01)


def test_a_plain_reinitialisation_waits_for_a_frame_without_outliers(fresh):
    cam = Camera(fresh)
    fresh.configure(lost_frames=1, init_robust="none")
    r = fresh.frame(_outlier_frame(cam), cam.covariances(), dt=DT)
    assert r.status == "lost" and "RMS error" in r.error
    assert cam.send(fresh).ok
    fresh.configure(init_robust="cauchy")


def test_entropy_above_the_hard_limit_means_lost(fresh):
    fresh.configure(entropy_lost=-1000.0)
    r = Camera(fresh).send(fresh)
    assert r.status == "lost" and "entropy" in r.error
    assert_zero(r)


def test_reset_with_a_guess_starts_from_it(fresh):
    cam = Camera(fresh)
    mask = np.zeros(len(fresh.model), bool)
    mask[:3] = True  # too few for PnP, but a guess needs none
    assert fresh.frame(cam.keypoints(), mask=mask, dt=DT).status == "lost"
    assert fresh.reset(T_co=cam.T_co).ok
    r = fresh.frame(cam.keypoints(), mask=mask, dt=DT)
    assert r.ok
    assert np.allclose(r.pose[:3, 3], cam.T_co[:3, 3], atol=0.02)


# --------------------------------------------------------------------------------------------
# Teach-by-showing


def _shown_pose(client):
    """A desired pose other than the configured one: 4 cm to the side, tilted by 0.2 rad."""
    T = np.asarray(client.config["T_cdo"]).copy()
    T[:3, :3] = Rotation.from_rotvec([0.0, 0.2, 0.0]).as_matrix() @ T[:3, :3]
    T[:3, 3] += [0.04, 0.0, 0.02]
    return T


def test_teach_collects_teach_frames_then_servo_goes_to_the_taught_pose(fresh):
    assert fresh.configure(teach_frames=5).ok
    shown = Camera(fresh, T_co=_shown_pose(fresh), noise_px=0.5, seed=1)
    replies = [fresh.teach(shown.keypoints(), shown.covariances()) for _ in range(5)]
    assert [r.status for r in replies] == ["collecting"] * 4 + ["ok"], [r.raw for r in replies]
    assert [r.raw["frames"] for r in replies] == [1, 2, 3, 4, 5]
    for r in replies:
        assert_zero(r)
    T_taught = np.asarray(replies[-1].raw["T_cdo"])
    assert np.linalg.norm(T_taught[:3, 3] - shown.T_co[:3, 3]) < 0.003
    assert np.allclose(fresh.ping().raw["config"]["T_cdo"], T_taught)
    # Servo from the default start: the camera ends where it was shown the part.
    cam = Camera(fresh)
    cam.T_cdo = shown.T_co
    run_episode(fresh, cam)
    te, re = cam.errors()
    assert te < 0.003 and re < math.radians(1.0), (te, math.degrees(re))


@pytest.mark.slow
def test_teach_without_a_pose_is_lost_and_keeps_the_desired_pose(fresh):
    assert fresh.configure(teach_frames=3).ok
    before = fresh.ping().raw["config"]["T_cdo"]
    nothing = np.zeros((len(fresh.model), 2))
    mask = np.zeros(len(fresh.model), bool)
    replies = [fresh.teach(nothing, mask=mask) for _ in range(3)]
    assert [r.status for r in replies] == ["collecting", "collecting", "lost"]
    assert "teach-by-showing failed" in replies[-1].error
    assert_zero(replies[-1])
    assert fresh.ping().raw["config"]["T_cdo"] == before


def test_teach_restart_drops_the_frames_collected_so_far(fresh):
    assert fresh.configure(teach_frames=3).ok
    shown = Camera(fresh, T_co=_shown_pose(fresh))
    assert fresh.teach(shown.keypoints()).raw["frames"] == 1
    assert fresh.ping().raw["teaching"] == 1
    r = fresh.teach(shown.keypoints(), restart=True)
    assert r.status == "collecting" and r.raw["frames"] == 1


def test_configure_abandons_a_teach_in_progress(fresh):
    assert fresh.configure(teach_frames=3).ok
    shown = Camera(fresh, T_co=_shown_pose(fresh))
    fresh.teach(shown.keypoints())
    assert fresh.configure(gain=0.9).ok
    assert fresh.ping().raw["teaching"] == 0


def test_malformed_teach_is_an_error_naming_the_field(fresh):
    r = fresh.request({"type": "teach", "keypoints": [[1.0, 2.0]], "restart": False})
    assert r.status == "error" and r.error.startswith("keypoints")
    r = fresh.request({"type": "teach", "keypoints": [[1.0, 2.0]] * 9, "restart": 1})
    assert r.status == "error" and r.error.startswith("restart")
    r = fresh.request({"type": "teach", "seq": 0, "keypoints": [[1.0, 2.0]] * 9})
    assert r.status == "error" and r.error.startswith("seq")
    assert fresh.configure(teach_frames=0).error.startswith("teach_frames")
    assert fresh.ping().raw["teaching"] == 0


# --------------------------------------------------------------------------------------------
# Malformed requests: each answered with an error naming the field, then a valid request works


def _image_header(shape=(480, 640, 3), dtype="uint8"):
    return {
        "type": "frame",
        "seq": 0,
        "stamp": time.time(),
        "image": {"shape": list(shape), "dtype": dtype},
    }


def _frame_with(client, **changes):
    h = valid_frame(client, 0)
    h.update(changes)
    return [json.dumps(h).encode()]


def _frame_raw(client, field, text):
    """A valid frame whose ``field`` is written as the raw JSON ``text``."""
    h = valid_frame(client, 0)
    h[field] = "@@"
    return [json.dumps(h).replace('"@@"', text).encode()]


def _frame_edit(client, path, value):
    h = valid_frame(client, 0)
    node = h
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return [json.dumps(h).encode()]


MALFORMED = {
    "not_json": (lambda c: [b"{type: frame"], "header"),
    "not_utf8": (lambda c: [b"\xff\xfe{}"], "header"),
    "header_not_object": (lambda c: [b"[1, 2]"], "header"),
    "empty_message": (lambda c: [b""], "header"),
    "missing_type": (lambda c: [b'{"seq": 1}'], "type"),
    "unknown_type": (lambda c: [b'{"type": "move_robot"}'], "type"),
    "duplicate_key": (lambda c: [b'{"type": "ping", "type": "ping"}'], "header"),
    "nan_literal": (lambda c: _frame_raw(c, "dt", "NaN"), "header"),
    "infinity_literal": (lambda c: _frame_raw(c, "stamp", "Infinity"), "header"),
    "missing_seq": (
        lambda c: [json.dumps({**valid_frame(c, 0), "seq": None} | {}).encode()],
        "seq",
    ),
    "absent_seq": (
        lambda c: [json.dumps({k: v for k, v in valid_frame(c, 0).items() if k != "seq"}).encode()],
        "seq",
    ),
    "extra_field": (lambda c: _frame_with(c, velocity=[1, 0, 0, 0, 0, 0]), "velocity"),
    "seq_string": (lambda c: _frame_with(c, seq="7"), "seq"),
    "seq_bool": (lambda c: _frame_with(c, seq=True), "seq"),
    "seq_float": (lambda c: _frame_with(c, seq=1.5), "seq"),
    "seq_negative": (lambda c: _frame_with(c, seq=-1), "seq"),
    "stamp_string": (lambda c: _frame_with(c, stamp="now"), "stamp"),
    "stamp_overflow": (lambda c: _frame_raw(c, "stamp", "1e400"), "stamp"),
    "seq_huge": (lambda c: _frame_raw(c, "seq", "1" + "0" * 400), "seq"),
    "keypoint_huge_int": (
        lambda c: _frame_edit(c, ["keypoints", 1, 0], 10**400),
        "keypoints[1][0]",
    ),
    "stamp_future": (lambda c: _frame_with(c, stamp=time.time() + 3600), "stamp"),
    "dt_negative": (lambda c: _frame_with(c, dt=-0.03), "dt"),
    "dt_zero": (lambda c: _frame_with(c, dt=0), "dt"),
    "too_few_keypoints": (lambda c: _frame_with(c, keypoints=[[320.0, 240.0]] * 8), "keypoints"),
    "keypoint_three_coords": (
        lambda c: _frame_edit(c, ["keypoints", 2], [1.0, 2.0, 3.0]),
        "keypoints[2]",
    ),
    "keypoint_string": (lambda c: _frame_edit(c, ["keypoints", 0, 1], "240"), "keypoints[0][1]"),
    "keypoint_bool": (lambda c: _frame_edit(c, ["keypoints", 0, 0], True), "keypoints[0][0]"),
    "keypoint_outside_image": (
        lambda c: _frame_edit(c, ["keypoints", 4], [700.0, 100.0]),
        "keypoints[4]",
    ),
    "keypoint_negative": (
        lambda c: _frame_edit(c, ["keypoints", 4], [-0.5, 100.0]),
        "keypoints[4]",
    ),
    "keypoints_not_list": (lambda c: _frame_with(c, keypoints={"u": 1}), "keypoints"),
    "covariance_not_spd": (
        lambda c: _frame_edit(c, ["covariances", 1], [[1.0, 2.0], [2.0, 1.0]]),
        "covariances[1]",
    ),
    "covariance_asymmetric": (
        lambda c: _frame_edit(c, ["covariances", 3], [[1.0, 0.5], [0.0, 1.0]]),
        "covariances[3]",
    ),
    "covariance_zero": (
        lambda c: _frame_edit(c, ["covariances", 0], [[0.0, 0.0], [0.0, 0.0]]),
        "covariances[0]",
    ),
    "covariance_shape": (
        lambda c: _frame_edit(c, ["covariances", 0], [1.0, 1.0]),
        "covariances[0][0]",
    ),
    "covariances_count": (
        lambda c: _frame_with(c, covariances=[[[1.0, 0.0], [0.0, 1.0]]]),
        "covariances",
    ),
    "covariance_for_missing_keypoint": (
        lambda c: _frame_edit(c, ["keypoints", 0], None),
        "covariances[0]",
    ),
    "keypoints_and_image": (
        lambda c: _frame_with(c, image={"shape": [480, 640, 3], "dtype": "uint8"}),
        "keypoints",
    ),
    "payload_on_keypoint_frame": (
        lambda c: [json.dumps(valid_frame(c, 0)).encode(), b"\x00" * 16],
        "payload",
    ),
    "image_payload_size_mismatch": (
        lambda c: [json.dumps(_image_header()).encode(), b"\x00" * 1000],
        "payload",
    ),
    "image_payload_missing": (lambda c: [json.dumps(_image_header()).encode()], "payload"),
    "image_wrong_shape": (
        lambda c: [json.dumps(_image_header((240, 320, 3))).encode(), b"\x00" * (240 * 320 * 3)],
        "image.shape",
    ),
    "image_wrong_dtype": (
        lambda c: [json.dumps(_image_header(dtype="float32")).encode(), b"\x00" * (480 * 640 * 12)],
        "image.dtype",
    ),
    "too_many_parts": (lambda c: [b'{"type": "ping"}', b"a", b"b"], "payload"),
    "oversized_header": (lambda c: [b'{"type": "ping", "pad": "' + b"x" * 70000 + b'"}'], "header"),
    "oversized_message": (
        lambda c: [json.dumps(_image_header()).encode(), b"\x00" * (17 * 2**20)],
        "message",
    ),
    "ping_with_field": (lambda c: [b'{"type": "ping", "verbose": true}'], "verbose"),
    "configure_bad_K": (
        lambda c: [
            json.dumps({"type": "configure", "K": [[0, 0, 320], [0, 615, 240], [0, 0, 1]]}).encode()
        ],
        "K",
    ),
    "configure_unknown_object": (
        lambda c: [b'{"type": "configure", "object": "teapot"}'],
        "object",
    ),
    "configure_negative_gain": (lambda c: [b'{"type": "configure", "gain": -1}'], "gain"),
    "configure_v_max_zero": (
        lambda c: [b'{"type": "configure", "v_max": [0.1, 0.1, 0, 0.1, 0.1, 0.1]}'],
        "v_max[2]",
    ),
    "configure_unknown_field": (lambda c: [b'{"type": "configure", "speed": 3}'], "speed"),
    "configure_gate_one": (lambda c: [b'{"type": "configure", "gate": 1}'], "gate"),
    "configure_unknown_kernel": (
        lambda c: [b'{"type": "configure", "init_robust": "tukey"}'],
        "init_robust",
    ),
    "configure_unknown_covariance": (
        lambda c: [b'{"type": "configure", "covariance": "diagonal"}'],
        "covariance",
    ),
    "reset_not_rigid": (
        lambda c: [json.dumps({"type": "reset", "T_co": (2 * np.eye(4)).tolist()}).encode()],
        "T_co",
    ),
    "reset_behind_camera": (
        lambda c: [
            json.dumps({"type": "reset", "T_co": np.diag([1.0, 1, 1, 1]).tolist()}).encode()
        ],
        "T_co",
    ),
}


@pytest.mark.parametrize("kind", sorted(MALFORMED))
def test_malformed_request_is_an_error_naming_the_field_and_serving_goes_on(fresh, kind):
    make, field = MALFORMED[kind]
    cam = Camera(fresh)
    assert cam.send(fresh, seq=0).ok
    r = fresh.request(*make(fresh))
    assert r.status == "error", r.raw
    assert r.error.startswith(field + ":"), r.error
    assert_zero(r)
    ok = cam.send(fresh, seq=1)
    assert ok.ok, ok.raw


def test_malformed_frame_does_not_advance_the_sequence(fresh):
    cam = Camera(fresh)
    assert cam.send(fresh, seq=0).ok
    assert fresh.request(*_frame_with(fresh, seq=1, dt=-1.0)).status == "error"
    assert cam.send(fresh, seq=1).ok


def test_image_frame_the_detector_cannot_take_is_a_clear_error(fresh):
    # Without keypoint_net (or its weights) image frames are unavailable; with the shipped
    # weights a 300x400 camera is no integer multiple of the network's 240x320. Either way:
    # "image:", zero velocity, and the server keeps serving.
    K = [[380.0, 0.0, 200.0], [0.0, 380.0, 150.0], [0.0, 0.0, 1.0]]
    assert fresh.configure(K=K, width=400, height=300).ok
    r = fresh.frame_image(np.zeros((300, 400, 3), np.uint8))
    assert r.status == "error" and r.error.startswith("image:"), r.error
    assert "keypoint_net" in r.error or "(240, 320, 3)" in r.error, r.error
    assert_zero(r)
    assert fresh.configure(**DEFAULTS).ok
    assert Camera(fresh).send(fresh, seq=0).ok


def test_a_full_resolution_camera_image_is_served_by_the_half_resolution_network(fresh):
    pytest.importorskip("keypoint_net")
    r = fresh.frame_image(np.zeros((480, 640, 3), np.uint8))
    assert r.status != "error", r.error


# --------------------------------------------------------------------------------------------
# Fuzz: random headers and payloads never crash the server nor move the robot on error

JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda kids: (
        st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4)
    ),
    max_leaves=12,
)
FIELDS = ["type", "seq", "stamp", "dt", "keypoints", "covariances", "image", "T_co", "K", "gain"]


@st.composite
def mutated_frames(draw):
    """A valid frame with one random edit (a field replaced, removed or added, or an element)."""
    cam_kp = draw(st.sampled_from(["keypoints", "covariances"]))
    op = draw(st.sampled_from(["replace", "remove", "add", "element"]))
    return cam_kp, op, draw(JSON), draw(st.sampled_from(FIELDS)), draw(st.integers(0, 8))


def _apply(h, mutation):
    target, op, value, field, index = mutation
    if op == "replace":
        h[field] = value
    elif op == "remove":
        h.pop(field, None)
    elif op == "add":
        h["x_" + field] = value
    else:
        h[target][index] = value
    return h


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(mutation=mutated_frames(), payloads=st.lists(st.binary(max_size=64), max_size=2))
def test_fuzzed_frames_never_crash_and_errors_never_move(fresh, server, mutation, payloads):
    h = _apply(valid_frame(fresh, 10**6), mutation)
    try:
        raw = json.dumps(h, allow_nan=True).encode()
    except (TypeError, ValueError):
        raw = b"{}"
    r = fresh.request(raw, *payloads)
    assert r.status in bridge.STATUSES
    if r.status != "ok":
        assert_zero(r)
    if r.status == "error":
        assert r.error
    assert server[0].poll() is None


@settings(
    max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(parts=st.lists(st.binary(max_size=200), min_size=1, max_size=3))
def test_fuzzed_bytes_never_crash_the_server(fresh, server, parts):
    r = fresh.request(*parts)
    assert r.status == "error"
    assert_zero(r)
    assert fresh.ping().ok


@settings(
    max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    index=st.integers(0, 8),
    coord=st.integers(0, 1),
    bad=st.sampled_from(
        [float("nan"), float("inf"), -float("inf"), -1.0, 1e6, "1", True, None, []]
    ),
)
def test_any_invalid_keypoint_value_is_an_error_with_zero_velocity(fresh, index, coord, bad):
    h = valid_frame(fresh, 10**7)
    h["keypoints"][index][coord] = bad
    r = fresh.request(json.dumps(h).encode())
    assert r.status == "error" and r.error.startswith(("keypoints", "header")), r.error
    assert_zero(r)
