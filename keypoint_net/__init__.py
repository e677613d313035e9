"""keypoint_net: PVNet-style keypoints with covariances for jaxvs, in JAX (issue 5).

Modules (one concept each; see README.md, "Keypoint network"):
  render     domain-randomised MuJoCo renders: RGB, mask, keypoints, pose
  data       sharded, resumable, parallel datasets
  model      the Flax network, ``apply(params, image) -> Outputs(seg, vectors)``
  voting     fixed-shape RANSAC voting: keypoints, 2x2 covariances, detection flags
  calibrate  covariance scale for 95 % ellipse coverage
  train      losses, optax training, checkpoints and loss log
  evaluate   2D error, 2D projection, ADD-0.1d of ``jaxvs.pnp`` poses, coverage
  weights    shipped weights and their manifest
  pipeline   render, train, calibrate, save, evaluate one part
  cli        ``jaxvs render-keypoints | train-keypoints | eval-keypoints``

Uses jaxvs only through its public modules (objects, pnp, metrics).
"""


def load_detector(object_name: str, weights=None, seed: int = 0):
    """A jitted per-frame detector from shipped or given weights (what ``jaxvs serve`` calls).

    Args:
      object_name: a part with shipped weights (``keypoint_net/weights/NAME.npz``).
      weights: optional path of a weights file instead.
      seed: base of the voting's PRNG keys; frame ``i`` uses ``fold_in(seed, i)``.

    Returns:
      ``detect(image) -> (z (N, 2) px, Q (N, 2, 2) px^2, mask (N,) bool)`` for an
      ``image`` of the weights' size ``(H, W, 3)`` uint8, in that image's pixels; the camera
      must be the weights' ``K`` (``keypoint_net.weights.load(name).K``).

    Raises:
      keypoint_net.weights.WeightsNotFoundError: no weights for ``object_name``/``weights``.
    """
    import itertools

    import jax
    import numpy as np

    from keypoint_net import voting
    from keypoint_net import weights as _weights

    w = _weights.load(weights if weights is not None else object_name)
    run = jax.jit(lambda x, k: voting.detect(w.params, x, k, w.model_cfg, w.vote_cfg, w.cov_scale))
    base = jax.random.PRNGKey(seed)
    counter = itertools.count()
    H, W = w.image_size

    def detect(image):
        image = np.asarray(image)
        if image.shape != (H, W, 3) or image.dtype != np.uint8:
            raise ValueError(
                f"image must be ({H}, {W}, 3) uint8 for the {object_name!r} weights, got "
                f"{image.shape} {image.dtype}"
            )
        kp = run(image, jax.random.fold_in(base, next(counter)))
        return np.asarray(kp.uv), np.asarray(kp.cov), np.asarray(kp.ok)

    return detect
