"""Benchmark of the second stage beside the full-frame network, in one process.

Printed: frames/s of (a) the full-frame network and voting on the 320x240 box average of a
640x480 camera image (the shipped first stage, :func:`keypoint_net.closed_loop.network_view`),
and (b) the second stage on the same image: the crop (:func:`keypoint_net.crop.sample`, the
pyramid included), its network and voting, and the keypoints mapped back
(:func:`keypoint_net.zoom.detect`); each jitted, one image per call, timed with
``block_until_ready`` after warm-up, and the ratio (b) / (a). The second stage's weights are the
shipped ``keypoint_net/weights/zoom`` file where there is one, else a network of
``keypoint_net.train_zoom``'s default widths at random (its speed does not depend on the values).

Run from the repository root: ``python -m benchmarks.bench_zoom [--object gear] [--frames 20]``.
"""

from __future__ import annotations

import argparse
import os
import platform

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.bench_keypoints import _rate  # noqa: E402
from keypoint_net import closed_loop, crop, model, voting, weights, zoom  # noqa: E402


def _second_stage(name: str, w1):
    path = closed_loop.ZOOM_DIR / f"{name}_zoom.npz"
    if path.is_file():
        return weights.load(path), str(path)
    cfg = model.ModelConfig(widths=(16, 24, 32, 64, 128), context=(2,))
    params = model.init(jax.random.PRNGKey(0), cfg, (128, 128))
    info = {"zoom": {"crop": {"size": 128, "fill": 0.75, "levels": 3, "min_radius_px": 4.0}}}
    w2 = weights.Weights(params, cfg, voting.DEFAULT, 1.0, 2 * w1.K, (480, 640), info)
    return w2, "random (train_zoom's default widths)"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--object", default="gear")
    ap.add_argument("--frames", type=int, default=20)
    args = ap.parse_args(argv)
    w1 = weights.load(args.object)
    w2, which = _second_stage(args.object, w1)
    rng = np.random.default_rng(0)
    image = jnp.asarray(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8))
    win = crop.window(jnp.array([300.0, 220.0]), jnp.float32(60.0), zoom.crop_config(w2))

    full = jax.jit(lambda x, k: voting.detect(w1.params, closed_loop.network_view(x, 2), k,
                                              w1.model_cfg, w1.vote_cfg))  # fmt: skip
    f1 = _rate(lambda i: full(image, jax.random.PRNGKey(i)), args.frames)
    f2 = _rate(lambda i: zoom.detect(w2, image, win, jax.random.PRNGKey(i)), args.frames)
    print(f"device: {jax.devices()[0].device_kind} ({platform.machine()}, "
          f"{os.cpu_count()} cores); second stage: {which}")  # fmt: skip
    print(f"(a) full-frame network + voting, 320x240 of a 640x480 image: {f1:.1f} frames/s")
    size = zoom.crop_config(w2).size
    print(f"(b) second stage, {size}x{size} crop + network + voting: {f2:.1f} frames/s "
          f"({f2 / f1:.2f} x (a))")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
