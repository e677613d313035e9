"""Specification of keypoint_net.train and keypoint_net.model (tiny images, a tiny network)."""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from keypoint_net import data, model, render, train  # noqa: E402

TINY = model.ModelConfig(widths=(8, 8, 16, 16, 16))
CFG = render.RenderConfig(height=32, width=48, distance=(0.12, 0.2))
TC = train.TrainConfig(steps=12, batch_size=4, lr=3e-3, warmup=2, log_every=1, ckpt_every=4)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("kp") / "ds"
    data.generate(out, "gear", 4, 0, CFG, shard_size=4, workers=0, progress=False)
    return data.load(out)


@pytest.fixture(scope="module")
def trained(tiny_dataset, tmp_path_factory):
    """Two calls: steps 1-6, then resumed from the checkpoint up to 12 (one compiled step)."""
    out = tmp_path_factory.mktemp("run")
    _, first = train.train(tiny_dataset, out, TC, TINY, progress=False, until=6)
    params, second = train.train(tiny_dataset, out, TC, TINY, progress=False)
    return out, params, first, second


@pytest.mark.slow
def test_a_few_steps_reduce_the_loss(trained):
    _, _, first, second = trained
    losses = np.array([row[1] for row in first + second])
    assert len(losses) == TC.steps
    assert losses[-3:].mean() < 0.8 * losses[:3].mean()


@pytest.mark.slow
def test_loss_log_and_checkpoint_are_written(trained):
    out, _, _, _ = trained
    rows = (out / "loss_log.csv").read_text().strip().splitlines()
    assert rows[0] == "step,loss,seg,vec,lr,seconds" and len(rows) == TC.steps + 1
    assert (out / "checkpoint.msgpack").stat().st_size > 0


@pytest.mark.slow
def test_training_resumes_from_the_checkpoint(trained):
    _, _, first, second = trained
    assert [row[0] for row in first] == list(range(1, 7))
    assert [row[0] for row in second] == list(range(7, TC.steps + 1))


def test_target_vectors_are_unit_and_point_at_the_keypoint():
    kp = jnp.array([[[10.5, 3.0]]])
    v = np.asarray(train.target_vectors(kp, 8, 16))  # (1, 8, 16, 1, 2)
    np.testing.assert_allclose(np.linalg.norm(v, axis=-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(v[0, 3, 0, 0], [1.0, 0.0], atol=1e-3)  # row 3, col 0: to the right


def test_random_crops_shift_keypoints_with_the_image(tiny_dataset):
    rgb = jnp.asarray(tiny_dataset.rgb)
    kp = jnp.asarray(tiny_dataset.keypoints)
    x, m, k = train.random_crop(jax.random.PRNGKey(0), rgb, jnp.asarray(tiny_dataset.mask), kp,
                                (16, 32))  # fmt: skip
    assert x.shape == (4, 16, 32, 3) and m.shape == (4, 16, 32)
    shift = np.asarray(kp - k)  # the same integer offset for every keypoint of an image
    np.testing.assert_allclose(shift, np.round(shift), atol=1e-4)
    np.testing.assert_allclose(shift, np.broadcast_to(shift[:, :1], shift.shape), atol=1e-4)


@pytest.mark.slow
def test_network_outputs_have_input_resolution(trained):
    _, params, _, _ = trained
    f = lambda x: model.apply(params, x, TINY)  # noqa: E731
    out = jax.eval_shape(f, jax.ShapeDtypeStruct((2, 32, 48, 3), jnp.uint8))
    assert out.seg.shape == (2, 32, 48) and out.vectors.shape == (2, 32, 48, 9, 2)
    single = jax.eval_shape(f, jax.ShapeDtypeStruct((32, 48, 3), jnp.float32))
    assert single.seg.shape == (32, 48) and single.vectors.shape == (32, 48, 9, 2)


def test_step_schedule_warms_up_then_decays_to_the_floor():
    tc = train.TrainConfig(steps=200, lr=1e-3, warmup=10, final_lr_ratio=0.02)
    lrs = np.array([train.learning_rate(tc, s) for s in range(tc.steps + 1)])
    assert lrs[0] == 0.0 and np.all(np.diff(lrs[:11]) > 0)  # linear warm-up
    np.testing.assert_allclose(lrs[10], 1e-3, rtol=1e-12)  # the peak after the warm-up
    assert np.all(np.diff(lrs[10:]) <= 0)  # cosine decay, monotone
    np.testing.assert_allclose(lrs[-1], 2e-5, rtol=1e-9)  # ends at lr * final_lr_ratio


def test_clock_schedule_follows_the_seconds_not_the_steps():
    tc = train.TrainConfig(steps=10**7, lr=1e-3, warmup=10, seconds=100.0)
    assert train.learning_rate(tc, 5, 0.0) == pytest.approx(0.5e-3)  # warm-up by steps
    assert train.learning_rate(tc, 10**5, 0.0) == pytest.approx(1e-3)
    assert train.learning_rate(tc, 10**5, 50.0) == pytest.approx(0.5 * (1e-3 + 2e-5))
    assert train.learning_rate(tc, 10**5, 100.0) == pytest.approx(2e-5)
    assert train.learning_rate(tc, 10**5, 1e4) == pytest.approx(2e-5)  # past the end: the floor


@pytest.mark.slow
def test_clock_budget_stops_training_and_the_checkpoint_keeps_the_seconds(tiny_dataset, tmp_path):
    tc = dataclasses.replace(TC, steps=10**6, seconds=1.5, ckpt_every=10**9)
    _, history = train.train(tiny_dataset, tmp_path, tc, TINY, progress=False)
    assert 1 < len(history) < 10**6  # stopped by the clock, not by the step cap
    step_fn, opt = train.make_step(tc, TINY)
    like = train.init_state(model.init(jax.random.PRNGKey(0), TINY, (32, 48)), opt)
    state, record = train.load_checkpoint(tmp_path / "checkpoint.msgpack", like, tc, 0)
    assert record["seconds"] == 1.5 and record["seed"] == tc.seed
    assert 1.5 <= float(state.seconds) < 60.0
    assert int(state.step) == history[-1][0]
    _, more = train.train(tiny_dataset, tmp_path, tc, TINY, progress=False)
    assert more == []  # resumed with the budget spent: nothing more to train


def test_configs_differing_only_in_schedule_share_one_compiled_step():
    a = train.TrainConfig(steps=100, lr=1e-3, seed=1)
    b = dataclasses.replace(a, steps=10**7, seconds=300.0, lr=5e-4, seed=2, warmup=7)
    assert train.make_step(a, TINY)[0] is train.make_step(b, TINY)[0]
    assert (
        train.make_step(a, TINY)[0]
        is not train.make_step(dataclasses.replace(a, batch_size=a.batch_size + 1), TINY)[0]
    )


def test_a_checkpoint_from_before_the_clock_resumes_with_the_clock_at_zero(tiny_dataset, tmp_path):
    import flax.serialization

    tc = dataclasses.replace(TC, steps=3, ckpt_every=10**9)
    train.train(tiny_dataset, tmp_path, tc, TINY, progress=False)
    ckpt = tmp_path / "checkpoint.msgpack"
    raw = flax.serialization.msgpack_restore(ckpt.read_bytes())
    del raw["seconds"]  # the layout written before TrainState had the clock
    ckpt.write_bytes(flax.serialization.msgpack_serialize(raw))
    _, more = train.train(tiny_dataset, tmp_path, dataclasses.replace(tc, steps=5), TINY,
                          progress=False)  # fmt: skip
    assert [row[0] for row in more] == [4, 5]


def test_a_foreign_checkpoint_is_a_value_error_naming_the_file(tiny_dataset, tmp_path):
    (tmp_path / "checkpoint.msgpack").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="checkpoint.msgpack is not a training checkpoint"):
        train.train(tiny_dataset, tmp_path, TC, TINY, progress=False)
