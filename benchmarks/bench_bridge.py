"""Request-reply latency of the robot bridge for keypoint frames on loopback.

``jaxvs serve`` runs as a separate process (as on the robot's server); this process is the
client (:class:`jaxvs.bridge.Client`, REQ socket). A closed loop as a robot would run it: each
frame's keypoints are the projections (0.5 px noise) of a free-flying camera that then moves with
the returned velocity, so the filter does real work every frame. After ``--warmup`` frames,
``--frames`` request-reply round trips are timed (``time.perf_counter`` around
``Client.frame``: JSON encoding, ZeroMQ both ways, validation, the jitted EKF-PBVS step, limits,
reply decoding). Also timed, in this process, the server's own ``Server.handle`` (no sockets), to
split the figure into compute and transport.

``--image``: image frames instead. The client renders the 480 x 640 camera image of a normal
scene at the camera's pose (:class:`keypoint_net.scene.ServoScene`, outside the timed span) and
sends it; the server area-averages it to the network's 240 x 320, runs the shipped network and
voting (on the GPU where there is one), then the EKF step. The round trip then includes 0.9 MB
of payload each way's worth of copying and the network.

Run from the repository root: ``python -m benchmarks.bench_bridge [--frames 3000] [--image]
[--server-cpu CORE] [--server-dispatch sync|async]`` (``--server-cpu`` pins the server:
``jaxvs serve --cpu CORE``; ``--server-dispatch`` is passed as ``jaxvs serve --dispatch``).
Targets: median <= 1 ms, p99 <= 5 ms (keypoint frames).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import time

import numpy as np
from scipy.spatial.transform import Rotation

from jaxvs import bridge

DT = 1.0 / 30.0


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Camera:
    def __init__(self, X, K, T_cdo, seed=0):
        self.X, self.K, self.T_cdo = X, K, T_cdo
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec([0.25, -0.2, 0.35]).as_matrix() @ self.T_cdo[:3, :3]
        T[:3, 3] = [0.03, -0.02, 0.30]
        self.T = T

    def keypoints(self):
        p = self.X @ self.T[:3, :3].T + self.T[:3, 3]
        uv = p[:, :2] / p[:, 2:] * [self.K[0, 0], self.K[1, 1]] + [self.K[0, 2], self.K[1, 2]]
        return uv + self.rng.normal(0.0, 0.5, uv.shape)

    def move(self, v):
        R = Rotation.from_rotvec(-v[3:] * DT).as_matrix()
        self.T[:3, 3] = R @ self.T[:3, 3] - v[:3] * DT
        self.T[:3, :3] = R @ self.T[:3, :3]


def _stats(x_s):
    x = np.asarray(x_s) * 1e3
    return dict(
        median=float(np.median(x)),
        p90=float(np.percentile(x, 90)),
        p99=float(np.percentile(x, 99)),
        max=float(x.max()),
        mean=float(x.mean()),
    )


def _scene(name):
    from keypoint_net import render, scene

    cfg = render.RenderConfig(height=480, width=640)
    z3 = np.zeros((2, 3))
    params = scene.SceneParams(z3, z3 + 0.01, np.stack([np.eye(3)] * 2), np.zeros(2, bool),
                               np.zeros(3), False, 0)  # fmt: skip
    return scene.ServoScene(name, cfg), params, render.camera_matrix(cfg)


def run_loop(client, cam, frames, episode, image=None):
    cov = np.broadcast_to(np.eye(2) * 0.25, (len(cam.X), 2, 2))
    lat, statuses = [], {}
    for i in range(frames):
        if i % episode == 0:
            client.reset()
            cam.reset()
        if image is not None:
            img = image[0].render(cam.T, i, image[1])
            t0 = time.perf_counter()
            r = client.frame_image(img, dt=DT)
            lat.append(time.perf_counter() - t0)
            statuses[r.status] = statuses.get(r.status, 0) + 1
            cam.move(r.velocity)
            continue
        z = cam.keypoints()
        t0 = time.perf_counter()
        r = client.frame(z, cov, dt=DT)
        lat.append(time.perf_counter() - t0)
        statuses[r.status] = statuses.get(r.status, 0) + 1
        cam.move(r.velocity)
    return lat, statuses


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--object", default="gear")
    ap.add_argument("--method", default="ekf")
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--episode", type=int, default=300, help="frames between resets")
    ap.add_argument("--json", default=None, help="also write the figures to this file")
    ap.add_argument("--image", action="store_true", help="480x640 image frames (keypoint_net)")
    ap.add_argument("--weights", default=None, help="keypoint_net weights (default: shipped)")
    ap.add_argument(
        "--server-cpu", type=int, default=None, help="pass --cpu CORE to jaxvs serve (pinned)"
    )
    ap.add_argument(
        "--server-dispatch",
        choices=("sync", "async"),
        default="sync",
        help="pass --dispatch to jaxvs serve (sync: its default)",
    )
    args = ap.parse_args(argv)

    endpoint = f"tcp://127.0.0.1:{_port()}"
    cmd = [sys.executable, "-m", "jaxvs.cli", "serve", "--bind", endpoint, "--quiet"]
    cmd += ["--object", args.object, "--method", args.method]
    if args.server_cpu is not None:
        cmd += ["--cpu", str(args.server_cpu)]
    cmd += ["--dispatch", args.server_dispatch]
    image = None
    if args.image:
        sc, params, K = _scene(args.object)
        image = (sc, params)
        cmd += ["--intrinsics", *map(str, (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))]
        if args.weights:
            cmd += ["--keypoint-weights", args.weights]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        for line in proc.stdout:
            if "listening on" in line:
                break
        with bridge.Client(endpoint, timeout=10.0) as client:
            info = client.ping().raw
            cam = Camera(
                np.asarray(info["keypoints"]),
                np.asarray(info["config"]["K"]),
                np.asarray(info["config"]["T_cdo"]),
            )
            run_loop(client, cam, args.warmup, args.episode, image)
            lat, statuses = run_loop(client, cam, args.frames, args.episode, image)
            compiled = client.ping().raw["compiled"]
    finally:
        proc.terminate()
        proc.wait(10)
    if image is not None:
        rt = _stats(lat)
        print(json.dumps(dict(command="python -m benchmarks.bench_bridge " + " ".join(
            argv or sys.argv[1:]), frames=args.frames, statuses=statuses, round_trip_ms=rt,
            load_average=os.getloadavg()), indent=2))  # fmt: skip
        print(f"image frames 480x640: round trip median {rt['median']:.2f} ms, "
              f"p99 {rt['p99']:.2f} ms, statuses {statuses}")  # fmt: skip
        if args.json:
            with open(args.json, "w") as f:
                json.dump(dict(round_trip_ms=rt, statuses=statuses, frames=args.frames), f)
        return 0

    # The server's own work, in this process, on the same kind of frames (no sockets).
    import jax

    server = bridge.Server(bridge.ServoConfig(object=args.object, method=args.method))
    cfg = server.servo.cfg
    cam = Camera(np.asarray(server.servo.c.X_o, float), np.asarray(cfg.K), np.asarray(cfg.T_cdo))
    cov = np.broadcast_to(np.eye(2) * 0.25, (len(cam.X), 2, 2)).tolist()
    handle = []
    for i in range(args.warmup + args.frames):
        if i % args.episode == 0:
            server.handle([b'{"type": "reset"}'])
            cam.reset()
            seq0 = i
        h = {"type": "frame", "seq": i - seq0, "stamp": time.time(), "dt": DT}
        h.update(keypoints=cam.keypoints().tolist(), covariances=cov)
        raw = json.dumps(h).encode()
        t0 = time.perf_counter()
        r = server.handle([raw])
        json.dumps(r)
        dt = time.perf_counter() - t0
        if i >= args.warmup:
            handle.append(dt)
        cam.move(np.asarray(r["velocity"]))

    result = dict(
        command="python -m benchmarks.bench_bridge " + " ".join(argv or sys.argv[1:]),
        machine=f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"{platform.system()} {platform.release()}",
        python=platform.python_version(),
        jax=f"{jax.__version__} ({jax.default_backend()})",
        load_average=os.getloadavg(),
        frames=args.frames,
        statuses=statuses,
        round_trip_ms=_stats(lat),
        server_handle_ms=_stats(handle),
        compiled=compiled,
    )
    print(json.dumps(result, indent=2))
    rt = result["round_trip_ms"]
    print(
        f"round trip: median {rt['median']:.3f} ms, p99 {rt['p99']:.3f} ms "
        f"(targets 1 / 5 ms: {'met' if rt['median'] <= 1 and rt['p99'] <= 5 else 'NOT met'})"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
