"""``jaxvs demo``: one closed-loop episode on a kinematic free-flying camera, servoing on the demo
part (:mod:`jaxvs.demo_part`) with noisy synthetic keypoints."""

from __future__ import annotations

import time

from jaxvs.episodes import servo
from jaxvs.interfaces.cli.common import flagged

__all__ = ["add_command", "cmd_demo"]

# The library's argument names -> the flags of jaxvs demo (for its error messages).
_FLAGS = {
    "sigma_px": "--noise-px",
    "p_outlier": "--outlier-rate",
    "p_dropout": "--dropout-rate",
    "steps": "--steps",
    "gain": "--gain",
}


def add_command(sub) -> None:
    """Register ``jaxvs demo`` on an argparse subparsers object."""
    d = sub.add_parser(
        "demo",
        help="one closed-loop episode on a free-flying camera",
        description="One closed-loop episode on a kinematic free-flying camera (like ViSP's "
        "vpSimulatorCamera) with noisy synthetic keypoints; prints the final translation and "
        "rotation errors.",
    )
    d.add_argument(
        "--method",
        choices=servo.METHODS,
        default="ekf",
        help="EKF-PBVS (the paper's), PBVS on per-frame PnP, or IBVS",
    )
    d.add_argument("--seed", type=int, default=0, help="seed of the trial and its noise")
    d.add_argument("--steps", type=int, default=300, help="frames at 30 Hz")
    d.add_argument("--gain", type=float, default=1.0, help="control gain lambda, 1/s")
    d.add_argument("--noise-px", type=float, default=1.0, help="keypoint noise std, px")
    d.add_argument(
        "--outlier-rate", type=float, default=0.0, help="fraction of keypoints that are outliers"
    )
    d.add_argument(
        "--dropout-rate", type=float, default=0.0, help="fraction of keypoints not detected"
    )
    d.add_argument("--plot", default=None, help="write pose error and velocity to this PNG")
    d.set_defaults(func=cmd_demo)


def cmd_demo(args) -> int:
    from jaxvs import cache

    cache.enable_compilation_cache()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxvs import evaluation
    from jaxvs.episodes import trials, worlds
    from jaxvs.evaluation import metrics
    from jaxvs.sensing import camera, detector
    from jaxvs.sensing.demo_part import demo_keypoints

    X_o = jnp.asarray(demo_keypoints(), jnp.float32)
    K = camera.intrinsics(615.0, 615.0, 320.0, 240.0)  # RealSense D435 colour, 640x480
    family, options = evaluation.METHODS[args.method]  # the preset jaxvs evaluate runs
    try:  # each checks its own arguments; the message names the flag
        noise = detector.SyntheticNoise(
            sigma_px=args.noise_px, p_outlier=args.outlier_rate, p_dropout=args.dropout_rate
        )
        cfg = servo.EpisodeConfig(steps=args.steps)
        controller = servo.make_controller(family, X_o, K, cfg.dt, gain=args.gain, **options)
    except ValueError as err:
        raise flagged(err, _FLAGS) from None
    key_trial, key_run = jax.random.split(jax.random.PRNGKey(args.seed))
    trial = trials.sample(key_trial, X_o, K)
    world = worlds.free_camera()

    def detect(k, T_co):
        return detector.synthetic(k, T_co, X_o, K, noise)

    run = jax.jit(lambda k, tr: servo.episode(k, tr, world, detect, controller, cfg))
    print(
        f"jaxvs demo: {args.method} on a free-flying camera, {args.steps} steps at 30 Hz, seed {args.seed}"
    )
    t0 = time.perf_counter()
    ep = jax.block_until_ready(run(key_run, trial))
    elapsed = time.perf_counter() - t0
    te0 = float(metrics.translation_error(trial.T_co, trial.T_cdo))
    re0 = float(np.rad2deg(metrics.rotation_error(trial.T_co, trial.T_cdo)))
    sc = servo.score(ep, trial, X_o, diameter=0.08, cfg=cfg)
    print(f"initial error:  translation {te0 * 1000:7.1f} mm   rotation {re0:6.1f} deg")
    print(
        f"final error:    translation {float(sc['te']) * 1000:7.2f} mm   rotation "
        f"{float(np.rad2deg(sc['re'])):6.2f} deg"
    )
    print(
        f"converged: {bool(sc['converged'])} after {int(sc['steps'])} steps   "
        f"path-length ratio {float(sc['lr']):.3f}   success: {bool(sc['success'])}"
    )
    print(f"(compile + run {elapsed:.1f} s)")
    if args.plot:
        _plot_episode(ep, trial, cfg, args.plot)
        print(f"plot written to {args.plot}")
    return 0


def _plot_episode(ep, trial, cfg, path) -> None:
    """Pose error and commanded twist of the episode over time, written to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from jaxvs.evaluation import metrics

    n = int(ep.steps_run)
    tt = np.arange(n) * cfg.dt
    te = np.asarray(metrics.translation_error(ep.T_co[:n], trial.T_cdo)) * 1000
    re = np.rad2deg(np.asarray(metrics.rotation_error(ep.T_co[:n], trial.T_cdo)))
    v = np.asarray(ep.v[:n])
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    ax[0].plot(tt, te, label="translation (mm)")
    ax[0].plot(tt, re, label="rotation (deg)")
    ax[0].set_xlabel("time (s)")
    ax[0].set_title("pose error")
    ax[0].legend()
    for i, name in enumerate(["vx", "vy", "vz", "wx", "wy", "wz"]):
        ax[1].plot(tt, v[:, i], label=name)
    ax[1].set_xlabel("time (s)")
    ax[1].set_title("camera velocity (m/s, rad/s)")
    ax[1].legend(ncol=2, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
