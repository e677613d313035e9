"""The bridge's parts in this process: validation, limits, the image path, CURVE, the CLI.

The loopback protocol against a separate ``jaxvs serve`` process is test_bridge_protocol.py.
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is first imported: offscreen renders

from helpers import look_at_part, render_servo_scene  # noqa: E402

from jaxvs import bridge, cli  # noqa: E402

CFG = bridge.ServoConfig()
N = 9


def kp_frame(**changes):
    h = {
        "type": "frame",
        "seq": 0,
        "stamp": 1.0,
        "keypoints": [[100.0 + 10 * i, 200.0] for i in range(N)],
        "covariances": [[[1.0, 0.0], [0.0, 1.0]]] * N,
    }
    h.update(changes)
    return h


# --------------------------------------------------------------------------------------------
# Validation


def test_valid_keypoint_frame_parses_to_arrays():
    f = bridge.parse_frame(kp_frame(), [], CFG, N)
    assert f.z.shape == (N, 2) and f.Q.shape == (N, 2, 2) and f.mask.all()


def test_fast_and_element_wise_parsing_agree():
    h = kp_frame()
    fast = bridge.parse_frame(h, [], CFG, N, fast=True)
    slow = bridge.parse_frame(h, [], CFG, N, fast=False)
    assert np.array_equal(fast.z, slow.z) and np.array_equal(fast.Q, slow.Q)


def test_null_keypoints_are_masked_out():
    h = kp_frame()
    h["keypoints"][2] = None
    h["covariances"][2] = None
    f = bridge.parse_frame(h, [], CFG, N)
    assert not f.mask[2] and f.mask.sum() == N - 1


def test_missing_covariances_default_to_sigma_px():
    h = kp_frame()
    del h["covariances"]
    f = bridge.parse_frame(h, [], CFG, N)
    assert np.allclose(f.Q, np.eye(2) * CFG.sigma_px**2)


def test_nan_literal_is_rejected_by_the_json_decoder():
    with pytest.raises(bridge.ProtocolError) as e:
        bridge.parse_header(b'{"type": "frame", "dt": NaN}')
    assert e.value.field == "header"


def test_boolean_keypoint_is_rejected():  # (the server takes the fast path only without booleans)
    h = kp_frame()
    h["keypoints"][0][0] = True
    with pytest.raises(bridge.ProtocolError) as e:
        bridge.parse_frame(h, [], CFG, N, fast=False)
    assert e.value.field == "keypoints[0][0]"


def test_configure_keeps_unset_fields():
    cfg = bridge.parse_configure({"type": "configure", "gain": 0.3}, CFG)
    assert cfg.gain == 0.3 and cfg.K == CFG.K and cfg.v_max == CFG.v_max


def test_configure_rejects_principal_point_outside_the_image():
    with pytest.raises(bridge.ProtocolError) as e:
        bridge.parse_configure({"type": "configure", "width": 100}, CFG)
    assert e.value.field == "K"


@pytest.mark.parametrize(
    "fields, name",
    [
        ({"sigma_px": 1e-25}, "sigma_px"),  # sigma^2 = 0 in float32: every keypoint dropped
        ({"sigma_px": 5e-4}, "sigma_px"),
        ({"K": [[1e39, 0, 320], [0, 615, 240], [0, 0, 1]]}, "K"),  # inf in float32
        ({"K": [[615, 0, 320], [0, 2e6, 240], [0, 0, 1]]}, "K"),
    ],
)
def test_configure_refuses_values_the_float32_servo_cannot_hold(fields, name):
    with pytest.raises(bridge.ProtocolError) as e:
        bridge.parse_configure({"type": "configure", **fields}, CFG)
    assert e.value.field == name


def test_desired_pose_must_be_rigid():
    T = np.eye(4)
    T[0, 1] = 0.5
    T[2, 3] = 0.2
    with pytest.raises(bridge.ProtocolError) as e:
        bridge.parse_configure({"type": "configure", "T_cdo": T.tolist()}, CFG)
    assert e.value.field == "T_cdo"


@pytest.mark.parametrize(
    "changes, name",
    [
        ({"method": "lqr"}, "method"),
        ({"covariance": "diagonal"}, "covariance"),
        ({"gate": 1.0}, "gate"),
        ({"width": 0}, "width"),
        ({"min_keypoints": 2}, "min_keypoints"),
        ({"teach_frames": 1.5}, "teach_frames"),
        ({"gain": -1.0}, "gain"),
        ({"max_age": float("nan")}, "max_age"),
        ({"slow_factor": 2.0}, "slow_factor"),
        ({"K": ((615.0, 0.0, 320.0), (0.0, 615.0, 240.0))}, "K"),
        ({"v_max": (0.1,) * 5 + (0.0,)}, "v_max"),
    ],
)
def test_a_servo_config_made_in_python_is_checked_naming_the_field(changes, name):
    with pytest.raises(ValueError, match=f"^{name} must"):
        bridge.ServoConfig(**changes)
    assert bridge.ServoConfig(max_age=None, gate=None, entropy_lost=-30.0).gate is None


@pytest.mark.parametrize(
    "endpoint,local",
    [
        ("tcp://127.0.0.1:5555", True),
        ("tcp://127.4.0.9:1", True),
        ("tcp://localhost:5555", True),
        ("tcp://[::1]:5555", True),
        ("ipc:///tmp/jaxvs", True),
        ("tcp://*:5555", False),
        ("tcp://0.0.0.0:5555", False),
        ("tcp://192.168.1.10:5555", False),
        ("tcp://eth0:5555", False),
    ],
)
def test_only_loopback_and_ipc_endpoints_count_as_local(endpoint, local):
    assert bridge.is_local_endpoint(endpoint) is local


def test_server_refuses_a_non_loopback_bind_without_curve():
    with pytest.raises(ValueError, match="CURVE"):
        bridge.Server(bind="tcp://0.0.0.0:5555", image_detector=lambda im: None)


def test_cli_refuses_a_non_loopback_bind_without_keys(capsys):
    assert cli.main(["serve", "--bind", "tcp://0.0.0.0:5555"]) == 2
    assert "CURVE" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# Limits

V_MAX = np.array([0.1, 0.1, 0.1, 0.5, 0.5, 0.5])
A_MAX = np.array([0.5, 0.5, 0.5, 2.0, 2.0, 2.0])
vec6 = st.lists(st.floats(-10, 10), min_size=6, max_size=6).map(np.array)


@settings(max_examples=200, deadline=None)
@given(v=vec6, v_last=vec6.map(lambda v: np.clip(v, -V_MAX, V_MAX)), dt=st.floats(1e-3, 0.2))
def test_limited_velocity_is_within_every_axis_limit(v, v_last, dt):
    out = np.asarray(bridge.limit_velocity(v, v_last, V_MAX, A_MAX, dt))
    assert np.all(np.abs(out) <= V_MAX * (1 + 1e-6))
    assert np.all(np.abs(out - v_last) <= A_MAX * dt * (1 + 1e-6) + 1e-12)


@settings(max_examples=100, deadline=None)
@given(v=vec6)
def test_limited_velocity_keeps_the_direction(v):
    out = np.asarray(bridge.limit_velocity(v, np.zeros(6), V_MAX, A_MAX, 1 / 30))
    assert np.allclose(np.cross(out[:3], v[:3]), 0, atol=1e-9)
    assert np.all(out * v >= -1e-12)


def test_small_commands_pass_the_limits_unchanged():
    v = np.array([0.001, -0.002, 0.0, 0.01, 0.0, -0.01])
    assert np.allclose(bridge.limit_velocity(v, v, V_MAX, A_MAX, 1 / 30), v)


def test_non_finite_command_is_limited_to_zero():
    v = np.array([np.nan, 0, 0, 0, 0, 0])
    assert np.array_equal(bridge.limit_velocity(v, np.zeros(6), V_MAX, A_MAX, 1 / 30), np.zeros(6))


# --------------------------------------------------------------------------------------------
# The image path: a stand-in detector, and the image detector plugin (jaxvs.plugins)


class FakeDetector:
    """Returns the desired pose's projections, whatever the image (and records what it saw)."""

    def __init__(self, server_cfg):
        from jaxvs import objects

        X = objects.get(server_cfg.object).keypoints
        T = np.asarray(server_cfg.T_cdo)
        T = T.copy()
        T[2, 3] += 0.1
        K = np.asarray(server_cfg.K)
        p = X @ T[:3, :3].T + T[:3, 3]
        self.z = p[:, :2] / p[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        self.seen = []

    def __call__(self, image):
        self.seen.append(image.copy())
        return self.z, np.broadcast_to(np.eye(2), (N, 2, 2)), np.ones(N, bool)


@pytest.fixture(scope="module")
def image_server():
    det = FakeDetector(CFG)
    server = bridge.Server(CFG, image_detector=det)
    return server, det


def handle(server, header, *payloads):
    return server.handle([json.dumps(header).encode(), *payloads])


@pytest.mark.slow
def test_image_frame_runs_the_detector_on_the_payload(image_server):
    server, det = image_server
    server.handle([b'{"type": "reset"}'])
    img = np.random.default_rng(0).integers(0, 255, (480, 640, 3), np.uint8)
    h = {
        "type": "frame",
        "seq": 0,
        "stamp": time.time(),
        "image": {"shape": [480, 640, 3], "dtype": "uint8"},
    }
    r = handle(server, h, img.tobytes())
    assert r["status"] == "ok", r
    assert np.array_equal(det.seen[-1], img)
    assert np.abs(r["velocity"]).max() > 0


def test_teach_from_images_sets_the_pose_the_detector_sees(image_server):
    server, det = image_server
    img = np.zeros((480, 640, 3), np.uint8)
    h = {"type": "teach", "image": {"shape": [480, 640, 3], "dtype": "uint8"}}
    replies = [handle(server, h, img.tobytes()) for _ in range(CFG.teach_frames)]
    assert [r["status"] for r in replies[:-1]] == ["collecting"] * (CFG.teach_frames - 1)
    assert replies[-1]["status"] == "ok", replies[-1]
    T_seen = np.array(CFG.T_cdo)
    T_seen[2, 3] += 0.1  # FakeDetector's keypoints are the desired pose's, 10 cm further
    np.testing.assert_allclose(replies[-1]["T_cdo"], T_seen, atol=1e-4)
    assert np.allclose(server.servo.cfg.T_cdo, replies[-1]["T_cdo"])
    assert handle(server, {"type": "configure", "T_cdo": CFG.T_cdo})["status"] == "ok"


def test_image_frame_with_a_short_payload_is_an_error(image_server):
    server, _ = image_server
    h = {
        "type": "frame",
        "seq": 99,
        "stamp": time.time(),
        "image": {"shape": [480, 640, 3], "dtype": "uint8"},
    }
    r = handle(server, h, b"\x00" * (480 * 640 * 3 - 1))
    assert r["status"] == "error" and r["error"].startswith("payload:")
    assert r["velocity"] == [0.0] * 6


def fake_plugin(monkeypatch, factory=None, name="fake"):
    """The plugins :func:`jaxvs.plugins.provider` finds: one, ``name``, whose ``image_detector``
    is ``factory`` (its calls recorded in the list returned), or none with ``factory=None`` (as
    where keypoint_net is not installed)."""
    from jaxvs import plugins

    calls = []

    def recording(*a, **kw):
        calls.append((a, kw))
        return factory(*a, **kw)

    found = () if factory is None else (plugins.Plugin(name=name, image_detector=recording),)
    monkeypatch.setattr(plugins, "available", lambda environ=None: found)
    return calls


def test_without_a_detector_plugin_image_frames_are_unavailable_with_a_reason(monkeypatch):
    fake_plugin(monkeypatch)
    with pytest.raises(bridge.ImageDetectorUnavailable, match="install keypoint_net"):
        bridge.load_image_detector("gear")
    server = bridge.Server(CFG)  # serves keypoint frames, and says why not images
    assert "install keypoint_net" in server.servo.image_detector
    r = handle(server, _image_frame(0), bytes(480 * 640 * 3))
    assert r["status"] == "error" and r["error"].startswith("image: image frames are unavailable")


def test_the_image_detector_is_the_plugins(monkeypatch, image_server, user_part):
    _, fake = image_server
    calls = fake_plugin(monkeypatch, lambda name, weights=None, mesh=None: fake)
    server = bridge.Server(CFG, keypoint_weights="w.npz")
    assert server.servo.image_detector is fake
    assert calls == [(("gear",), {"weights": "w.npz"})]  # no mesh for a built-in part
    from jaxvs import objects

    assert bridge.load_image_detector("block", None, user_part) is fake
    assert calls[-1] == (("block",), {"weights": None, "mesh": objects.UserPart(user_part)})


def test_a_plugin_that_cannot_make_a_detector_leaves_image_frames_unavailable(monkeypatch):
    def no_weights(name, weights=None, mesh=None):
        raise FileNotFoundError(f"no weights for {name!r}")

    fake_plugin(monkeypatch, no_weights, name="nets")
    with pytest.raises(bridge.ImageDetectorUnavailable) as e:
        bridge.load_image_detector("gear")
    assert str(e.value) == "nets could not load a detector for 'gear': no weights for 'gear'"
    with pytest.raises(bridge.ImageDetectorUnavailable, match="no weights"):  # named weights
        bridge.Server(CFG, keypoint_weights="w.npz")


@pytest.mark.slow
def test_shipped_keypoint_net_detector_serves_image_frames_of_its_size():
    pytest.importorskip("keypoint_net")
    from keypoint_net import weights

    detect = bridge.load_image_detector("gear")
    H, W = weights.load("gear").image_size
    z, Q, mask = detect(np.zeros((H, W, 3), np.uint8))
    assert z.shape == (9, 2) and Q.shape == (9, 2, 2) and mask.shape == (9,)
    assert np.all(np.isfinite(z)) and np.all(np.isfinite(Q))
    with pytest.raises(ValueError, match="image must be"):
        detect(np.zeros((H + 1, W, 3), np.uint8))


def test_a_double_size_image_gives_keypoints_in_its_own_pixels():
    pytest.importorskip("keypoint_net")
    from keypoint_net import weights

    H, W = weights.load("gear").image_size
    rng = np.random.default_rng(0)
    small = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    big = np.repeat(np.repeat(small, 2, 0), 2, 1)  # area-averages back to ``small`` exactly
    # two fresh detectors: the first frame of each votes with the same key
    z1, Q1, m1 = bridge.load_image_detector("gear")(small)
    z2, Q2, m2 = bridge.load_image_detector("gear")(big)
    np.testing.assert_array_equal(m1, m2)
    np.testing.assert_allclose(z2[m2], 2 * z1[m1] + 0.5, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(Q2[m2], 4 * Q1[m1], rtol=1e-5)


def test_a_second_server_in_the_process_reuses_the_compiled_controller(image_server):
    server, det = image_server
    other = bridge.Server(CFG, image_detector=det)
    assert other.servo.c is server.servo.c


def test_named_keypoint_weights_that_do_not_load_stop_the_server_starting(tmp_path):
    missing = str(tmp_path / "typo.npz")
    with pytest.raises(bridge.ImageDetectorUnavailable, match="typo.npz"):
        bridge.Server(CFG, keypoint_weights=missing)


def test_serve_with_keypoint_weights_that_do_not_load_exits_with_an_error(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.setattr(bridge.Server, "serve_forever", lambda self: None)  # never block
    missing = str(tmp_path / "typo.npz")
    rc = cli.main(["serve", "--bind", "tcp://127.0.0.1:*", "--keypoint-weights", missing,
                   "--quiet"])  # fmt: skip
    assert rc == 2
    last = capsys.readouterr().err.splitlines()[-1]  # after a --dispatch warning, if any
    assert last.startswith("error: ") and "typo.npz" in last


def test_configure_to_an_object_the_named_weights_do_not_fit_is_an_error_that_changes_nothing():
    keypoint_net = pytest.importorskip("keypoint_net")
    gear = os.path.join(os.path.dirname(keypoint_net.__file__), "weights", "gear.npz")
    server = bridge.Server(CFG, keypoint_weights=gear)
    detector = server.servo.image_detector
    assert callable(detector)
    r = handle(server, {"type": "configure", "object": "pipe", "gain": 0.5})
    assert r["status"] == "error" and r["error"].startswith("object: "), r
    assert "gear.npz" in r["error"]
    assert server.servo.cfg == CFG and server.servo.image_detector is detector


# --------------------------------------------------------------------------------------------
# Edge refinement of image frames (--refine edges), on a MuJoCo render at a known pose


def _kp_rms(T_a, T_b, K):
    """RMS distance, px, between the gear's keypoints projected at two poses."""
    from jaxvs import objects

    X = np.asarray(objects.get("gear").keypoints, np.float64)

    def proj(T):
        p = X @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
        return p[:, :2] / p[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]

    return float(np.sqrt(np.mean(np.sum((proj(T_a) - proj(T_b)) ** 2, -1))))


def _image_frame(seq):
    return {"type": "frame", "seq": seq, "stamp": 1.0,
            "image": {"shape": [480, 640, 3], "dtype": "uint8"}}  # fmt: skip


@pytest.fixture(scope="module")
def refine_case():
    """A server with edge refinement and one without (the same shipped detector), configured
    for the 640 x 480 camera the scene renders (the shipped weights' field of view), and a
    normal-condition render of the gear at a known pose."""
    pytest.importorskip("keypoint_net")
    from keypoint_net import render

    rc = render.RenderConfig(height=480, width=640)
    K = render.camera_matrix(rc)
    # max_reinit_rmse_px: let the network alone start the filter too (it is ~10 px off here).
    cfg = bridge.ServoConfig(K=tuple(map(tuple, K.tolist())), max_age=None,
                             max_reinit_rmse_px=100.0)  # fmt: skip
    T_true = look_at_part((-0.05, 0.04, 0.2), roll=-1.0)
    image = render_servo_scene("gear", T_true, rc)
    det = bridge.load_image_detector("gear")
    refining = bridge.Server(cfg, image_detector=det, refine="edges")
    plain = bridge.Server(cfg, image_detector=det)
    return refining, plain, det, image, T_true, K


@pytest.mark.slow
def test_refined_image_frame_is_closer_to_the_truth_than_the_network_alone(refine_case):
    refining, plain, det, image, T_true, K = refine_case
    assert handle(refining, {"type": "ping"})["refine"] == "edges"
    assert handle(plain, {"type": "ping"})["refine"] == "none"
    for server in (refining, plain):
        server.handle([b'{"type": "reset"}'])
    r = handle(refining, _image_frame(0), image.tobytes())
    r_net = handle(plain, _image_frame(0), image.tobytes())
    assert r["status"] == "ok" and r_net["status"] == "ok", (r, r_net)
    assert r["refined"] is True and 0 < r["refine_rms_px"] < 2.0, r
    assert "refined" not in r_net and "refine_rms_px" not in r_net  # optional fields
    err, err_net = _kp_rms(r["pose"], T_true, K), _kp_rms(r_net["pose"], T_true, K)
    z, _, mask = det(image)
    truth = np.asarray(handle(refining, {"type": "ping"})["keypoints"])  # the gear's X_o
    p = truth @ T_true[:3, :3].T + T_true[:3, 3]
    uv = p[:, :2] / p[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    err_kp = float(np.sqrt(np.mean(np.sum((z - uv)[mask] ** 2, -1))))
    assert err < 1.0 and err < 0.2 * err_net and err < 0.2 * err_kp, (err, err_net, err_kp)

    # The next frame starts from the filter's own prediction for it (Controller.prior).
    T_prior, ok = refining.servo._prior(refining.servo.cfg.dt)
    assert ok and _kp_rms(T_prior, T_true, K) < 2.0
    r1 = handle(refining, _image_frame(1), image.tobytes())
    assert r1["status"] == "ok" and r1["refined"] is True, r1
    assert _kp_rms(r1["pose"], T_true, K) < 1.0


@pytest.mark.slow
def test_a_black_image_frame_falls_back_to_the_network_keypoints(refine_case):
    refining, _, det, image, _, K = refine_case
    black = np.zeros_like(image)
    z, Q, mask = det(black)
    zr, Qr, mr, ok, rms, _ = refining.servo.refiner(black, z, Q, mask, K)
    assert not ok and rms == float("inf")
    np.testing.assert_array_equal(mr, mask)
    np.testing.assert_allclose(zr, z, rtol=1e-6, atol=1e-4)  # exactly, in float32
    np.testing.assert_allclose(Qr, Q, rtol=1e-6, atol=1e-6)
    for tracking in (False, True):  # from PnP only, and from the filter's prediction too
        refining.handle([b'{"type": "reset"}'])
        if tracking:
            assert handle(refining, _image_frame(0), image.tobytes())["refined"] is True
            assert refining.servo._prior(refining.servo.cfg.dt)[1]
        r = handle(refining, _image_frame(int(tracking)), black.tobytes())
        assert r["status"] in ("ok", "lost"), r
        assert r["refined"] is False and r["refine_rms_px"] is None, r


def test_edge_refinement_options_are_validated(monkeypatch, capsys, image_server):
    _, fake = image_server
    with pytest.raises(ValueError, match="refine must be one of"):
        bridge.Server(CFG, image_detector=fake, refine="sobel")
    with pytest.raises(SystemExit) as exit_:  # argparse: an error line and status 2
        cli.main(["serve", "--refine", "sobel"])
    assert exit_.value.code == 2 and "--refine" in capsys.readouterr().err
    # A K that is not the camera of the configured image size.
    off = dataclasses.replace(CFG, K=((615.0, 0.0, 100.0), (0.0, 615.0, 240.0), (0.0, 0.0, 1.0)))
    with pytest.raises(bridge.ProtocolError, match="K: with edge refinement"):
        bridge.Server(off, image_detector=fake, refine="edges")
    # Edge refinement without image frames (no keypoint_net weights): an error line, status 2.

    def unavailable(*a, **kw):
        raise FileNotFoundError("no weights for 'gear' in this test")

    fake_plugin(monkeypatch, unavailable)
    monkeypatch.setattr(bridge.Server, "serve_forever", lambda self: None)  # never block
    with pytest.raises(bridge.ImageDetectorUnavailable, match="needs image frames"):
        bridge.Server(CFG, refine="edges")
    rc = cli.main(["serve", "--bind", "tcp://127.0.0.1:*", "--refine", "edges", "--quiet"])
    assert rc == 2
    last = capsys.readouterr().err.splitlines()[-1]
    assert last.startswith("error: ") and "needs image frames" in last and "no weights" in last


@pytest.mark.slow
def test_configure_keeps_the_camera_fit_for_edge_refinement(refine_case):
    refining = refine_case[0]
    before = refining.servo.cfg
    r = handle(refining, {"type": "configure", "K": [[615.0, 0, 100.0], [0, 615.0, 240.0],
                                                     [0, 0, 1]]})  # fmt: skip
    assert r["status"] == "error" and r["error"].startswith("K: with edge refinement"), r
    assert refining.servo.cfg == before


# --------------------------------------------------------------------------------------------
# CURVE on a non-loopback bind (clients connect over loopback)


@pytest.fixture(scope="module")
def curve_server(tmp_path_factory, image_server):
    d = tmp_path_factory.mktemp("keys")
    assert cli.main(["keys", "--dir", str(d), "server", "robot", "intruder"]) == 0
    clients = d / "clients"
    clients.mkdir()
    (clients / "robot.key").write_bytes((d / "robot.key").read_bytes())
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    curve = bridge.Curve(server_secret=str(d / "server.key_secret"), clients=str(clients))
    server = bridge.Server(
        CFG, bind=f"tcp://0.0.0.0:{port}", curve=curve, image_detector=image_server[1]
    )
    server.serve_in_thread()
    yield f"tcp://127.0.0.1:{port}", d
    server.stop()


def test_curve_server_answers_an_authorised_client(curve_server):
    endpoint, d = curve_server
    keys = dict(server_key=str(d / "server.key"), client_secret=str(d / "robot.key_secret"))
    with bridge.Client(endpoint, timeout=5.0, **keys) as c:
        assert c.ping().ok


def test_curve_server_refuses_an_unauthenticated_client(curve_server):
    endpoint, _ = curve_server
    with bridge.Client(endpoint, timeout=1.0) as c, pytest.raises(TimeoutError):
        c.ping()


def test_a_request_that_cannot_be_sent_times_out_instead_of_blocking():
    """A REQ socket with no peer pipe blocks in send (as after a refused CURVE handshake, while
    it reconnects); a client whose connection is gone has none."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp://127.0.0.1:{port}"
    with bridge.Client(endpoint, timeout=0.3) as c:
        c._sock.disconnect(endpoint)
        with pytest.raises(TimeoutError, match="could not send"):
            c.ping()


def test_curve_server_refuses_a_client_whose_key_is_not_authorised(curve_server):
    endpoint, d = curve_server
    keys = dict(server_key=str(d / "server.key"), client_secret=str(d / "intruder.key_secret"))
    with bridge.Client(endpoint, timeout=1.0, **keys) as c, pytest.raises(TimeoutError):
        c.ping()


def test_generated_secret_keys_are_private(curve_server):
    _, d = curve_server
    assert os.stat(d / "server.key_secret").st_mode & 0o077 == 0


# --------------------------------------------------------------------------------------------
# A user's part (jaxvs serve --object NAME --mesh PATH)


@pytest.fixture(scope="module")
def user_part(tmp_path_factory):
    import trimesh

    path = tmp_path_factory.mktemp("part") / "block.stl"
    trimesh.creation.box(extents=(0.05, 0.03, 0.02)).export(path)
    return str(path)


@pytest.mark.slow
def test_a_users_part_is_served_with_its_own_keypoints(user_part):
    from jaxvs import objects

    cfg = bridge.ServoConfig(object="block", mesh=user_part)
    server = bridge.Server(cfg, image_detector=lambda im: None)
    info = handle(server, {"type": "ping"})
    want = objects.load(user_part, name="block").keypoints
    np.testing.assert_allclose(np.asarray(info["keypoints"]), want, atol=1e-6)
    assert "mesh" not in info["config"]  # server side, not a configure field


def test_configure_keeps_the_users_part_and_cannot_set_a_mesh(user_part):
    cfg = bridge.ServoConfig(object="block", mesh=user_part)
    assert bridge.parse_configure({"type": "configure", "gain": 0.5}, cfg).mesh == user_part
    assert bridge.parse_configure({"type": "configure", "object": "block"}, cfg).mesh == user_part
    assert bridge.parse_configure({"type": "configure", "object": "gear"}, cfg).mesh is None
    with pytest.raises(bridge.ProtocolError, match="mesh"):
        bridge.parse_configure({"type": "configure", "mesh": "/etc/passwd"}, cfg)
    with pytest.raises(bridge.ProtocolError, match="object"):  # unknown without its mesh
        bridge.parse_configure({"type": "configure", "object": "block"}, bridge.ServoConfig())


def test_serve_refuses_an_unreadable_mesh(tmp_path, capsys):
    bad = tmp_path / "nothing.stl"
    bad.write_text("not a mesh")
    rc = cli.main(["serve", "--object", "block", "--mesh", str(bad), "--quiet"])
    assert rc == 2
    assert "error" in capsys.readouterr().err


def test_cli_refuses_a_cpu_core_the_process_may_not_use(capsys):
    assert cli.main(["serve", "--cpu", "100000"]) == 2
    assert "--cpu 100000" in capsys.readouterr().err


def test_cli_pins_the_server_to_the_given_core_before_serving(monkeypatch, capsys):
    pinned = []
    monkeypatch.setattr(os, "sched_setaffinity", lambda pid, cores: pinned.append(set(cores)))

    class Unbindable:  # stops cmd_serve right after configuration, before any socket
        def __init__(self, *a, **kw):
            raise RuntimeError("not starting in this test")

    monkeypatch.setattr(bridge, "Server", Unbindable)
    core = min(os.sched_getaffinity(0))
    assert cli.main(["serve", "--cpu", str(core), "--quiet"]) == 2
    assert pinned == [{core}]
    assert "not starting in this test" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# What the server refuses to start from, and what it will not write


@pytest.fixture(scope="module")
def keypoint_server():
    return bridge.Server(bridge.ServoConfig(max_age=None))


def test_coincident_keypoints_do_not_start_the_servo(keypoint_server):
    # Nine keypoints on one pixel fit exactly with the part hundreds of metres away.
    server = keypoint_server
    server.handle([b'{"type": "reset"}'])
    r = handle(server, kp_frame(keypoints=[[100.0, 100.0]] * N, stamp=time.time()))
    assert r["status"] == "lost" and "depth" in r["error"], r
    assert r["velocity"] == [0.0] * 6


def test_a_reply_is_strict_json_or_an_error_saying_why():
    ok = bridge.protocol.reply("frame", "ok", seq=3, velocity=np.ones(6), entropy=-30.0)
    assert json.loads(bridge.protocol.encode_reply(ok))["status"] == "ok"
    bad = json.loads(bridge.protocol.encode_reply(dict(ok, entropy=float("inf"))))
    assert bad["status"] == "error" and "non-finite" in bad["error"] and bad["seq"] == 3


def test_a_vanishing_gain_stops_the_robot_rather_than_reply_an_infinite_entropy(keypoint_server):
    server = keypoint_server
    server.handle([b'{"type": "reset"}'])
    handle(server, {"type": "configure", "gain": 1e-30})
    try:
        det = FakeDetector(bridge.ServoConfig())
        h = kp_frame(keypoints=det.z.tolist(), stamp=time.time())
        r = handle(server, h)
        assert r["status"] == "lost" and "degenerate" in r["error"], r
        bridge.protocol.encode_reply(r)  # strict JSON as it is
    finally:
        handle(server, {"type": "configure", "gain": 1.0})


@pytest.mark.slow
def test_every_teach_reply_counts_its_own_frames_keypoints_and_the_last_adds_the_total(
    keypoint_server,
):
    server = keypoint_server
    det = FakeDetector(bridge.ServoConfig())
    counts = [9, 7, 8]
    assert handle(server, {"type": "configure", "teach_frames": 3})["status"] == "ok"
    try:
        replies = []
        for n in counts:
            h = {"type": "teach", "keypoints": [p if i < n else None
                                                for i, p in enumerate(det.z.tolist())]}  # fmt: skip
            replies.append(handle(server, h))
        assert [r["status"] for r in replies] == ["collecting", "collecting", "ok"], replies
        assert [r["n_keypoints"] for r in replies] == counts
        assert "n_keypoints_total" not in replies[0] and "n_keypoints_total" not in replies[1]
        assert replies[-1]["n_keypoints_total"] == sum(counts)
    finally:
        handle(server, {"type": "configure", "teach_frames": 10, "T_cdo": CFG.T_cdo})


def test_the_client_sends_numpy_scalars_as_json_numbers():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = bridge.Server(CFG, bind=f"tcp://127.0.0.1:{port}", image_detector=lambda im: None)
    server.serve_in_thread()
    try:
        with bridge.Client(f"tcp://127.0.0.1:{port}", timeout=5.0) as c:
            r = c.configure(gain=np.float32(0.5), min_keypoints=np.int64(5))
        assert r.ok, r.error
        assert r.raw["config"]["gain"] == 0.5 and r.raw["config"]["min_keypoints"] == 5
    finally:
        server.stop()


def test_the_server_logs_requests_and_frame_status_changes_only(keypoint_server, caplog):
    server = keypoint_server
    server._frame_status = None
    frames = [{"type": "frame", "seq": i, "status": s} for i, s in enumerate(["ok", "ok", "lost"])]
    with caplog.at_level("INFO", logger="jaxvs.bridge"):
        for reply in [{"type": "reset", "status": "ok"}, *frames]:
            server._log_reply(reply)
    assert [r.getMessage() for r in caplog.records] == [
        "reset: ok",
        "frame seq 0: ok",
        "frame seq 2: lost",
    ]


def test_the_frame_that_starts_the_filter_is_not_fused_a_second_time(keypoint_server):
    import jax

    from jaxvs import detector, objects, servo

    server = keypoint_server
    server.handle([b'{"type": "reset"}'])
    det = FakeDetector(bridge.ServoConfig())
    rng = np.random.default_rng(3)
    z = det.z + rng.normal(0.0, 1.0, det.z.shape)
    r = handle(server, kp_frame(keypoints=z.tolist(), stamp=time.time()))
    assert r["status"] == "ok" and r["n_used"] == N, r
    # The filter the server holds is the PnP start, predicted one frame: not the start updated
    # with the same keypoints again (which would halve its covariance).
    cfg = server.servo.cfg
    X_o = np.asarray(objects.get(cfg.object).keypoints, np.float32)
    ctrl = servo.ekf_controller(X_o, np.asarray(cfg.K, np.float32), cfg.dt, gate=0.99,
                                init_robust="cauchy")  # fmt: skip
    meas = detector.Measurement.create(
        z.astype(np.float32), np.broadcast_to(np.eye(2, dtype=np.float32), (N, 2, 2))
    )
    P0 = np.asarray(jax.jit(ctrl.init)(np.asarray(cfg.T_cdo, np.float32), meas).filter.P)
    P1 = np.asarray(server.servo.cs.filter.P)
    assert np.trace(P1) >= 0.99 * np.trace(P0)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["pbvs", "ibvs"])
def test_a_pnp_that_keeps_failing_loses_the_per_frame_servos_after_lost_frames(method):
    # Nine keypoints on one pixel: enough keypoints, no pose. A per-frame servo does not stay
    # ok (zero velocity, the previous pose) for ever: it is lost, then re-initialised.
    cfg = bridge.ServoConfig(method=method, max_age=None, lost_frames=3)
    server = bridge.Server(cfg)
    good = FakeDetector(cfg).z.tolist()
    r = handle(server, kp_frame(seq=0, keypoints=good, stamp=time.time()))
    assert r["status"] == "ok", r
    same = [[320.0, 240.0]] * N
    statuses = [
        handle(server, kp_frame(seq=i, keypoints=same, stamp=time.time()))["status"]
        for i in range(1, 4)
    ]
    assert statuses == ["ok", "ok", "lost"]
    r = handle(server, kp_frame(seq=4, keypoints=good, stamp=time.time()))
    assert r["status"] == "ok", r  # re-initialised by PnP on the next good frame


def test_the_refinement_settings_reach_the_server(monkeypatch, image_server):
    """``Server(refine_cfg=...)`` (``jaxvs serve --refine-paths one``: jaxvs.edges.SINGLE_PATH)
    is the refinement's configuration; anything but a RefineConfig is refused."""
    from helpers import refuse_to_serve

    from jaxvs import edges

    _, fake = image_server
    with pytest.raises(ValueError, match="refine_cfg must be a jaxvs.edges.RefineConfig"):
        bridge.Server(CFG, image_detector=fake, refine="edges", refine_cfg={"levels": 1})
    made = []

    class Recording:  # a stand-in for the edge refiner: no edge model, no compiling
        def __init__(self, object_name, mesh=None, refine_cfg=None):
            self.cfg = refine_cfg
            made.append(self)

        def warm_up(self, cfg):
            pass

    monkeypatch.setattr(bridge.detection, "EdgeRefiner", Recording)
    monkeypatch.setattr(bridge.detection, "_REFINERS", {})
    server = bridge.Server(CFG, image_detector=fake, refine="edges", refine_cfg=edges.SINGLE_PATH)
    assert server.servo.refiner.cfg is edges.SINGLE_PATH
    default = bridge.Server(CFG, image_detector=fake, refine="edges")
    assert default.servo.refiner.cfg is None and len(made) == 2  # one refiner per setting
    same = bridge.Server(CFG, image_detector=fake, refine="edges", refine_cfg=edges.RefineConfig())
    assert same.servo.refiner is default.servo.refiner  # the defaults, named or not: shared
    seen = refuse_to_serve(monkeypatch)
    for paths, expected in (
        ("one", edges.SINGLE_PATH),
        ("tracking", edges.TRACKING),
        ("wide", edges.WIDE),
        ("three", None),
    ):
        argv = ["serve", "--refine", "edges", "--refine-paths", paths, "--quiet"]
        assert cli.main(argv) == 2  # the stand-in refuses to start
        assert seen["kw"]["refine_cfg"] == expected
