"""keypoint_net: PVNet-style keypoints with covariances for jaxvs, in JAX.

Modules (one concept each; see docs/keypoint-network.md):
  render       domain-randomised MuJoCo renders: RGB, mask, keypoints, pose
  data         sharded, resumable, parallel datasets
  model        the Flax network, ``apply(params, image) -> Outputs(seg, vectors)``
  voting       fixed-shape RANSAC voting: keypoints, 2x2 covariances, detection flags
  calibrate    covariance scale for 95 % ellipse coverage
  train        losses, optax training, checkpoints and loss log (a package)
  evaluate     2D error, 2D projection, ADD-0.1d of ``jaxvs.pnp`` poses, coverage
  weights      shipped weights and their manifest
  crop, zoom   the second stage: crops around the part and their network
  scene        a trial's servo scene, rendered frame by frame
  closed_loop  the rendered closed loop: a ``jaxvs.detector.Detector`` of images (a package)
  pipeline     render, train, calibrate, save, evaluate one part
  cli          ``jaxvs render-keypoints | train-keypoints | eval-keypoints``
  plugin       the :mod:`jaxvs.plugins` entry point: commands and detectors
  train_all, train_zoom, zoom_manifest  the recipes behind the shipped weights

Uses jaxvs through its public modules (objects, pnp, metrics, ...) and its validation vocabulary
(``jaxvs._checks``).
"""


def load_detector(object_name: str, weights=None, seed: int = 0, mesh=None):
    """A jitted per-frame detector from shipped or given weights (what ``jaxvs serve`` calls).

    Args:
      object_name: a part with shipped weights (``keypoint_net/weights/NAME.npz``).
      weights: optional path of a weights file instead.
      seed: base of the voting's PRNG keys; frame ``i`` uses ``fold_in(seed, i)``.
      mesh: for a user's part, its CAD file or :class:`jaxvs.objects.UserPart` (file and load
        options), as the caller servoes on it. The weights must detect that part's keypoints
        (:func:`keypoint_net.weights.check_keypoints`); a built-in ``object_name`` is checked
        the same way against its keypoints.

    Returns:
      ``detect(image) -> (z (N, 2) px, Q (N, 2, 2) px^2, mask (N,) bool)`` for an ``image``
      (H, W, 3) uint8 of the weights' size or an integer multiple ``s`` of it (a 480 x 640
      camera image for the shipped 240 x 320 weights): the image is area-averaged down by ``s``
      and the keypoints and covariances returned in its own pixels
      (:func:`keypoint_net.voting.upscale`). The network was trained for the weights' ``K``
      (``keypoint_net.weights.load(name).K``, scaled by ``s``); cameras close to it work.

    Raises:
      keypoint_net.weights.WeightsNotFoundError: no weights for ``object_name``/``weights``.
      ValueError: the weights were trained for other keypoints than the part's (another keypoint
        count, units or mesh).
    """
    import itertools

    import jax
    import numpy as np

    from jaxvs import objects
    from keypoint_net import data, voting
    from keypoint_net import weights as _weights

    w = _weights.load(weights if weights is not None else object_name)
    part = objects.user_part(mesh)
    if part is not None or str(object_name).lower() in objects.names():
        obj = data.part(object_name, part)
        what = f"part {object_name!r}" + ("" if part is None else f" ({part})")
        _weights.check_keypoints(w, obj.keypoints, what)
    H, W = w.image_size
    base = jax.random.PRNGKey(seed)
    # Compiled here, ahead of time: a robot's first image frame must not wait for XLA.
    run = (
        jax.jit(lambda x, k: voting.detect(w.params, x, k, w.model_cfg, w.vote_cfg, w.cov_scale))
        .lower(jax.ShapeDtypeStruct((H, W, 3), np.uint8), base)
        .compile()
    )
    counter = itertools.count()

    def detect(image):
        image = np.asarray(image)
        s = image.shape[0] // H if image.ndim == 3 and image.shape[0] >= H else 0
        if image.dtype != np.uint8 or s < 1 or image.shape != (s * H, s * W, 3):
            raise ValueError(
                f"image must be ({H}, {W}, 3) uint8 or an integer multiple of that size for "
                f"the {object_name!r} weights, got {image.shape} {image.dtype}"
            )
        if s > 1:  # area average: what a camera binning its pixels would see
            small = image.reshape(H, s, W, s, 3).mean((1, 3))
            image = np.round(small).astype(np.uint8)
        kp = run(image, jax.random.fold_in(base, next(counter)))
        uv, cov = voting.upscale(np.asarray(kp.uv), np.asarray(kp.cov), float(s))
        return uv, cov, np.asarray(kp.ok)

    return detect
