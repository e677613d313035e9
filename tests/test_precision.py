"""Matrix products at full float32 precision on every backend (a GPU's default is TF32)."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import T_CDO, T_CO, X_O, K

from jaxvs import control, detector, ekf, pnp, se3, servo, so3, xla_options

F32 = jnp.float32
_DOT = re.compile(r"stablehlo\.dot_general[^\n]*")
_PRECISION = re.compile(r"precision = \[(\w+), (\w+)\]")


def _precisions(fn, *args) -> list[str]:
    """The operand precisions of every matrix product ``fn`` traces, two per product
    (``UNSPECIFIED`` for a product printed without them)."""
    text = jax.jit(fn).lower(*args).as_text()
    out = []
    for dot in _DOT.findall(text):
        m = _PRECISION.search(dot)
        out += list(m.groups()) if m else ["UNSPECIFIED", "UNSPECIFIED"]
    return out


def assert_full_precision(name, precisions) -> None:
    assert precisions, f"{name} traces no matrix product: nothing here is checked"
    assert set(precisions) == {"HIGHEST"}, f"{name} has products below full precision: {precisions}"


def _state():
    return ekf.init(jnp.asarray(T_CO, F32), jnp.eye(6, dtype=F32) * 1e-3)


def _meas():
    uv, _ = detector.project_model(
        jnp.asarray(T_CO, F32), jnp.asarray(X_O, F32), jnp.asarray(K, F32)
    )
    return uv, jnp.broadcast_to(jnp.eye(2, dtype=F32), (len(X_O), 2, 2))


CASES = {
    "so3.exp": (lambda w: so3.exp(w), (jnp.ones(3, F32),)),
    "se3.log": (se3.log, (jnp.asarray(T_CO, F32),)),
    "se3.compose": (se3.compose, (jnp.asarray(T_CO, F32), jnp.asarray(T_CDO, F32))),
    "ekf.predict": (lambda s: ekf.predict(s, jnp.ones(6, F32), 0.03, 0.01, 0.02), (_state(),)),
    "ekf.update": (
        lambda s, z, Q: ekf.update(s, z, Q, jnp.asarray(X_O, F32), jnp.asarray(K, F32))[0],
        (_state(), *_meas()),
    ),
    "control.velocity_covariance": (
        lambda s: control.velocity_covariance(s, jnp.asarray(T_CDO, F32), 1.0),
        (_state(),),
    ),
    "pnp.solve": (
        lambda z, Q: pnp.solve(z, Q, jnp.asarray(X_O, F32), jnp.asarray(K, F32))[0],
        _meas(),
    ),
}


@pytest.mark.parametrize("name", list(CASES))
def test_public_functions_trace_their_products_at_full_precision(name):
    fn, args = CASES[name]
    assert_full_precision(name, _precisions(fn, *args))


def test_a_users_own_product_keeps_the_users_precision():
    # Nothing global changes: only the library's own products are pinned.
    precisions = _precisions(lambda a: so3.exp(a) @ so3.exp(a), jnp.ones(3, F32))
    assert precisions.count("DEFAULT") == 2  # the user's product's two operands
    assert set(precisions) == {"HIGHEST", "DEFAULT"}  # and so3.exp's own


@pytest.mark.slow
def test_the_episode_engine_traces_the_controllers_products_at_full_precision():
    X = jnp.asarray(X_O, F32)
    Kj = jnp.asarray(K, F32)
    ctrl = servo.make_controller("ekf", X, Kj, 1 / 30)
    det = detector.stateless(lambda key, T: detector.synthetic(key, T, X, Kj))
    from jaxvs import scenarios, worlds

    sc = scenarios.sample(jax.random.PRNGKey(0), X, Kj, False)
    cfg = servo.EpisodeConfig(steps=2)
    world = worlds.free_camera(cfg.dt)
    fn = lambda k: servo.episode(k, sc, world, det, ctrl, cfg).v  # noqa: E731
    assert_full_precision("servo.episode", _precisions(fn, jax.random.PRNGKey(1)))


def test_full_precision_changes_nothing_on_the_cpu():
    a = np.random.default_rng(0).standard_normal((6, 6)).astype(np.float32)
    plain = jax.jit(lambda x: x @ x)(a)
    full = jax.jit(xla_options.full_precision(lambda x: x @ x))(a)
    np.testing.assert_array_equal(np.asarray(plain), np.asarray(full))
