"""keypoint_net's configurations refuse bad values when they are made, with a ValueError naming
the field, instead of failing deep inside a compiled program (an empty argmax, a gather out of
range) or running silently on nonsense (a negative covariance floor, a learning rate below 0, a
crop the network cannot take). Every configuration the shipped weights record still loads."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvs import cli as jaxvs_cli
from keypoint_net import model, render, train, voting, weights

BAD = [
    (voting.VotingConfig, "n_pixels", 1),
    (voting.VotingConfig, "n_hypotheses", 0),
    (voting.VotingConfig, "n_hypotheses", True),
    (voting.VotingConfig, "cos_threshold", 1.0),
    (voting.VotingConfig, "cos_threshold", 1.5),
    (voting.VotingConfig, "min_pixels", -1),
    (voting.VotingConfig, "seg_threshold", float("nan")),
    (voting.VotingConfig, "min_vote_ratio", 1.5),
    (voting.VotingConfig, "min_var", 0.0),
    (voting.VotingConfig, "min_var", float("nan")),
    (model.ModelConfig, "n_keypoints", 0),
    (model.ModelConfig, "widths", ()),
    (model.ModelConfig, "widths", (16, 32, 48, 96)),
    (model.ModelConfig, "widths", (16, 32, 0, 96, 192)),
    (model.ModelConfig, "widths", [16, 32, 48, 96, 192]),
    (model.ModelConfig, "context", (2, 0)),
    (model.ModelConfig, "dtype", "float16"),
    (render.RenderConfig, "height", 0),
    (render.RenderConfig, "width", 2.5),
    (render.RenderConfig, "fovy", 180.0),
    (render.RenderConfig, "distance", (0.45, 0.1)),
    (render.RenderConfig, "distance", (0.0, 0.1)),
    (render.RenderConfig, "distance", (0.1,)),
    (render.RenderConfig, "p_occlude", 2.0),
    (render.RenderConfig, "max_occlusion", -0.1),
    (render.RenderConfig, "max_distractors", -1),
    (render.RenderConfig, "augment", "yes"),
    (train.TrainConfig, "steps", -1),
    (train.TrainConfig, "batch_size", 0),
    (train.TrainConfig, "lr", -1e-3),
    (train.TrainConfig, "lr", float("inf")),
    (train.TrainConfig, "warmup", -1),
    (train.TrainConfig, "final_lr_ratio", 2.0),
    (train.TrainConfig, "seg_weight", -1.0),
    (train.TrainConfig, "weight_decay", float("nan")),
    (train.TrainConfig, "log_every", 0),
    (train.TrainConfig, "ckpt_every", 0),
    (train.TrainConfig, "crop", (17, 32)),
    (train.TrainConfig, "crop", (0, 32)),
    (train.TrainConfig, "crop", (32,)),
    (train.TrainConfig, "seconds", 0.0),
    (train.TrainConfig, "seconds", -5.0),
]


@pytest.mark.parametrize(("cls", "field", "value"), BAD, ids=lambda x: repr(x))
def test_a_bad_field_is_a_value_error_naming_it(cls, field, value):
    with pytest.raises(ValueError, match=field):
        cls(**{field: value})


@pytest.mark.parametrize("cls", [voting.VotingConfig, model.ModelConfig, render.RenderConfig])
def test_the_defaults_are_valid(cls):
    cls()


def test_training_defaults_and_what_the_compiled_step_ignores_are_valid():
    # make_step replaces the schedule fields with fixed values (lr 0, warm-up 1) to share a
    # compiled step: those must stay valid configurations.
    import dataclasses

    dataclasses.replace(train.TrainConfig(), **train.optimiser._NOT_IN_STEP)
    train.TrainConfig(steps=0, crop=(160, 192), seconds=100.0, seed=np.int64(3))


@pytest.mark.parametrize("name", ["cat", "connector", "gear", "pipe", "zigzag"])
def test_every_shipped_weights_file_records_valid_configurations(name):
    w = weights.load(name)  # builds its ModelConfig and VotingConfig
    assert w.vote_cfg == voting.DEFAULT
    render.RenderConfig.from_dict(w.info["render"])


def _field(h=16, w=16, k=3):
    seg = jnp.ones((h, w))
    vec = jax.random.normal(jax.random.PRNGKey(0), (h, w, k, 2))
    return seg, vec


def test_vote_refuses_a_seg_that_is_not_one_image():
    seg, vec = _field()
    with pytest.raises(ValueError, match=r"seg must have shape \(H, W\)"):
        voting.vote(jax.random.PRNGKey(0), seg[None], vec)


@pytest.mark.parametrize("cov_scale", [0.0, -2.0, float("nan"), np.array([1.0, -1.0, 1.0])])
def test_vote_refuses_a_cov_scale_that_is_not_positive(cov_scale):
    seg, vec = _field()
    with pytest.raises(ValueError, match="cov_scale must be finite and > 0"):
        voting.vote(jax.random.PRNGKey(0), seg, vec, cov_scale=cov_scale)


def test_vote_refuses_a_cov_scale_of_another_keypoint_count():
    seg, vec = _field()
    with pytest.raises(ValueError, match=r"cov_scale must be a scalar or \(3,\)"):
        voting.vote(jax.random.PRNGKey(0), seg, vec, cov_scale=np.ones(2))


def test_a_traced_cov_scale_passes_and_scales_the_covariances():
    seg, vec = _field()
    cfg = voting.VotingConfig(n_pixels=64, n_hypotheses=16, min_pixels=1)
    f = jax.jit(lambda s: voting.vote(jax.random.PRNGKey(0), seg, vec, cfg, s))
    a, b = f(jnp.float32(1.0)), f(jnp.float32(4.0))
    ok = np.asarray(a.ok)
    floor = cfg.min_var * np.eye(2)
    np.testing.assert_allclose(
        np.asarray(b.cov)[ok] - floor, 4.0 * (np.asarray(a.cov)[ok] - floor), rtol=1e-5, atol=1e-5
    )


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(batch=0), "batch must be an integer >= 1"),
        (dict(cov_scale=-1.0), "cov_scale must be a finite number in"),
        (dict(cov_scale=float("nan")), "cov_scale must be a finite number in"),
        (dict(rgb=np.zeros((0, 32, 32, 3), np.uint8)), "rgb must be a batch of images"),
        (dict(rgb=np.zeros((32, 32, 3), np.uint8)), "rgb must be a batch of images"),
    ],
    ids=["batch-0", "negative-cov-scale", "nan-cov-scale", "no-images", "one-unbatched-image"],
)
def test_predict_refuses_bad_arguments_before_running_the_network(kwargs, match):
    from keypoint_net import evaluate

    args = {"rgb": np.zeros((2, 32, 32, 3), np.uint8), **kwargs}
    with pytest.raises(ValueError, match=match):
        evaluate.predict(weights.load("gear"), **args)


def test_train_keypoints_reports_a_bad_batch_size_as_an_error():
    with pytest.raises(SystemExit) as exc:
        jaxvs_cli.main(["train-keypoints", "--object", "gear", "--batch", "0"])
    assert "error: batch_size must be an integer >= 1, got 0" in str(exc.value)


def test_train_keypoints_reports_a_crop_off_the_network_stride_as_an_error():
    with pytest.raises(SystemExit) as exc:
        jaxvs_cli.main(["train-keypoints", "--object", "gear", "--crop", "100", "128"])
    assert "error: crop[0] must be a multiple of 16 (the stride), got 100" in str(exc.value)
