"""Specification of jaxvs.flat: one buffer in, one buffer out, for one-call-at-a-time loops."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import X_O, K
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxvs import control, ekf, flat, xla_options


def _tree(dtype=jnp.float32):
    return {
        "a": jnp.arange(6, dtype=dtype).reshape(2, 3),
        "flag": jnp.array([True, False, True]),
        "count": jnp.array(7, jnp.int32),
        "b": (jnp.full((4,), -1.5, dtype), jnp.array(2.0, dtype)),
    }


def _assert_same_tree(x, y):
    lx, tx = jax.tree.flatten(x)
    ly, ty = jax.tree.flatten(y)
    assert tx == ty
    for a, b in zip(lx, ly, strict=True):
        assert np.asarray(a).dtype == np.asarray(b).dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_layout_dtype_is_the_common_float_type_of_the_leaves():
    assert flat.FlatLayout.of(_tree(jnp.float32)).dtype == np.float32
    assert flat.FlatLayout.of(_tree(jnp.float64)).dtype == np.float64
    assert flat.FlatLayout.of({"n": jnp.array([1, 2], jnp.int32)}).dtype == np.float32


def test_size_is_the_total_number_of_elements():
    assert flat.FlatLayout.of(_tree()).size == 6 + 3 + 1 + 4 + 1


def test_unpack_inverts_pack_with_each_leaf_in_its_own_dtype():
    tree = _tree()
    layout = flat.FlatLayout.of(tree)
    _assert_same_tree(jax.jit(lambda t: layout.unpack(layout.pack(t)))(tree), tree)


def test_view_on_the_host_inverts_pack_numpy():
    tree = _tree(jnp.float64)
    layout = flat.FlatLayout.of(tree)
    x = layout.pack_numpy(tree)
    assert isinstance(x, np.ndarray) and x.shape == (layout.size,)
    _assert_same_tree(layout.view(x), tree)
    _assert_same_tree(layout.view(layout.pack(tree)), tree)


def test_view_of_one_leaf_equals_that_leaf_of_the_whole_view():
    tree = _tree()
    layout = flat.FlatLayout.of(tree)
    x = layout.pack(tree)
    whole = jax.tree.leaves(layout.view(x))
    for i, leaf in enumerate(whole):
        np.testing.assert_array_equal(layout.view(x, leaf=i), leaf)


def _rows(tree, n=3):
    """``n`` different trees of ``tree``'s layout, stacked (row i scaled and offset by i)."""

    def row(i):
        return jax.tree.map(
            lambda a: a if a.dtype == jnp.bool_ else (a * (i + 1) + i).astype(a.dtype), tree
        )

    return jax.tree.map(lambda *a: jnp.stack(a), *[row(i) for i in range(n)])


def test_a_batch_of_vectors_views_as_a_batch_of_trees():
    layout = flat.FlatLayout.of(_tree())
    batch = _rows(_tree())
    x = layout.pack_numpy(batch)
    assert x.shape == (3, layout.size)
    _assert_same_tree(layout.view(x), batch)
    np.testing.assert_array_equal(layout.view(x, leaf=0), batch["a"])


def test_traced_unpack_of_a_batch_inverts_pack_of_a_batch():
    layout = flat.FlatLayout.of(_tree())
    batch = _rows(_tree())
    _assert_same_tree(jax.jit(lambda b: layout.unpack(layout.pack(b)))(batch), batch)


def test_layout_of_shape_structs_equals_layout_of_arrays():
    tree = _tree()
    assert flat.FlatLayout.of(jax.eval_shape(lambda: tree)) == flat.FlatLayout.of(tree)


def test_a_python_float_leaf_does_not_widen_the_vector():
    assert flat.FlatLayout.of({"a": jnp.zeros(3, jnp.float32), "h": 0.0}).dtype == np.float32


def test_integers_of_the_vectors_width_round_trip_by_their_bits():
    key_data = jax.random.key_data(jax.random.key(1234))  # uint32, large values
    tree = {"key": key_data, "n": jnp.array([2**31 - 1, -(2**31), 12345], jnp.int32),
            "x": jnp.zeros(2, jnp.float32)}  # fmt: skip
    layout = flat.FlatLayout.of(tree)
    assert layout.dtype == np.float32
    _assert_same_tree(layout.view(layout.pack(tree)), tree)
    _assert_same_tree(jax.jit(lambda t: layout.unpack(layout.pack(t)))(tree), tree)
    _assert_same_tree(layout.view(layout.pack_numpy(tree)), tree)


def test_a_prng_key_array_or_a_wider_integer_is_refused():
    with pytest.raises(ValueError, match="PRNG"):
        flat.FlatLayout.of({"key": jax.random.key(0), "x": jnp.zeros(2, jnp.float32)})
    with pytest.raises(ValueError, match="int64"):
        flat.FlatLayout.of({"n": jnp.array(1, jnp.int64), "x": jnp.zeros(2, jnp.float32)})


def test_a_leaf_of_another_dtype_is_a_type_error_naming_it():
    layout = flat.FlatLayout.of(_tree())
    other = dict(_tree())
    other["count"] = jnp.array(7.5, jnp.float32)
    with pytest.raises(TypeError, match=r"tree\['count'\]: expected dtype int32"):
        layout.pack(other)


def test_a_buffer_of_another_dtype_is_a_type_error_naming_flat():
    layout = flat.FlatLayout.of(_tree())
    with pytest.raises(TypeError, match="flat: expected dtype float32"):
        layout.view(np.zeros(layout.size, np.float64))


@settings(max_examples=30, deadline=None)
@given(
    shapes=st.lists(
        st.lists(st.integers(1, 4), min_size=0, max_size=3).map(tuple), min_size=1, max_size=5
    ),
    seed=st.integers(0, 2**31 - 1),
)
def test_round_trip_holds_for_any_shapes(shapes, seed):
    rng = np.random.default_rng(seed)
    tree = [jnp.asarray(rng.normal(size=s), jnp.float32) for s in shapes]
    layout = flat.FlatLayout.of(tree)
    _assert_same_tree(layout.unpack(layout.pack(tree)), tree)


def test_wrong_flat_shape_is_a_value_error_naming_flat():
    layout = flat.FlatLayout.of(_tree())
    with pytest.raises(ValueError, match=r"flat: expected shape \(\.\.\., 15\)"):
        layout.view(np.zeros(14, np.float32))
    with pytest.raises(ValueError, match="flat"):
        layout.unpack(jnp.zeros((15, 1)))
    with pytest.raises(ValueError, match="flat"):
        layout.unpack(jnp.zeros(()))


def test_a_tree_of_another_structure_or_shape_is_a_value_error():
    layout = flat.FlatLayout.of(_tree())
    other = dict(_tree())
    other["a"] = jnp.zeros((3, 2))
    with pytest.raises(ValueError, match=r"tree\['a'\]: expected shape \(2, 3\), got \(3, 2\)"):
        layout.pack(other)
    with pytest.raises(ValueError, match="structure"):
        layout.pack({"a": jnp.zeros((2, 3))})


def test_leaf_index_out_of_range_is_a_value_error_naming_leaf():
    layout = flat.FlatLayout.of(_tree())
    with pytest.raises(ValueError, match="leaf"):
        layout.view(np.zeros(15, np.float32), leaf=5)


def test_an_empty_tree_is_refused():
    with pytest.raises(ValueError, match="at least one"):
        flat.FlatLayout.of({})


def _servo_step(carry, z, Q, X_o, K_, T_cdo):
    state, v_c, _, _ = carry
    state = ekf.predict(state, v_c, 1 / 30, 0.01, 0.02)
    state, _ = ekf.update(state, z, Q, X_o, K_)
    v, Sigma_v = control.velocity_and_covariance(state, T_cdo, 0.5)
    return state, v, Sigma_v, control.entropy(Sigma_v)


def _servo_problem(dtype):
    c = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    T_co = np.eye(4)
    T_co[:3, 3] = [0.02, -0.01, 0.3]
    T_cdo = np.eye(4)
    T_cdo[:3, 3] = [0.0, 0.0, 0.15]
    state = ekf.init(c(T_co), c(np.diag([1e-4] * 3 + [1e-3] * 3)))
    p = X_O @ T_co[:3, :3].T + T_co[:3, 3] + [0.001, 0.0, 0.0]
    z = c((p[:, :2] / p[:, 2:]) * K[0, 0] + K[:2, 2])
    Q = c(np.broadcast_to(np.eye(2), (len(X_O), 2, 2)))
    carry = (state, c(np.full(6, 0.01)), c(np.zeros((6, 6))), c(0.0))
    return carry, (z, Q, c(X_O), c(K), c(T_cdo))


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_flat_recurrence_equals_the_pytree_step_bit_for_bit(dtype):
    # A regression sentinel: XLA may in principle fuse the packed program differently; with
    # jaxvs's compiler options (as bench_step and jaxvs serve compile) it does not.
    opts = xla_options.compiler_options()
    carry, inputs = _servo_problem(dtype)
    f, layout = flat.flat_recurrence(_servo_step, carry, compiler_options=opts)
    x = jnp.asarray(layout.pack_numpy(carry))
    reference = carry
    for _ in range(3):  # the output of one call is the input of the next
        x = f(x, *inputs)
        reference = jax.jit(_servo_step, compiler_options=opts)(reference, *inputs)
        _assert_same_tree(layout.view(x), reference)


@pytest.mark.slow
def test_flat_recurrence_vmaps_over_a_batch_of_vectors():
    carry, inputs = _servo_problem(jnp.float32)
    f, layout = flat.flat_recurrence(_servo_step, carry)
    carries = [carry, (carry[0], carry[1] * -2.0, carry[2], carry[3])]
    xs = jnp.stack([jnp.asarray(layout.pack_numpy(c)) for c in carries])
    batch = jax.vmap(f, in_axes=(0, None, None, None, None, None))(xs, *inputs)
    viewed = layout.view(batch)
    assert viewed[1].shape == (2, 6)
    for i, c in enumerate(carries):
        np.testing.assert_allclose(
            np.asarray(batch[i]), np.asarray(f(layout.pack(c), *inputs)), rtol=1e-5, atol=1e-7
        )
    assert not np.allclose(viewed[1][0], viewed[1][1])  # the rows are different trials


@pytest.mark.slow
def test_wrap_composes_with_scan_as_the_jitted_recurrence():
    carry, inputs = _servo_problem(jnp.float64)
    f, layout = flat.flat_recurrence(_servo_step, carry)
    g = layout.wrap(_servo_step)
    x0 = layout.pack(carry)
    scanned, _ = jax.lax.scan(lambda x, _: (g(x, *inputs), None), x0, None, length=3)
    x = x0
    for _ in range(3):
        x = f(x, *inputs)
    np.testing.assert_allclose(np.asarray(scanned), np.asarray(x), rtol=1e-12)


def test_f_given_a_batch_without_vmap_is_a_value_error_naming_x():
    carry, inputs = _servo_problem(jnp.float32)
    f, layout = flat.flat_recurrence(_servo_step, carry)
    with pytest.raises(ValueError, match=r"x: expected shape \(91,\).*vmap"):
        f(jnp.zeros((2, layout.size), jnp.float32), *inputs)


def test_a_step_that_changes_its_carry_is_a_value_error_at_trace_time():
    f, _ = flat.flat_recurrence(lambda c, y: (c[0] + y, c[0]), (jnp.zeros(3), jnp.zeros(2)))
    with pytest.raises(ValueError, match="step must return a carry like its first argument"):
        f(jnp.zeros(5), jnp.ones(3))


def test_a_step_that_changes_a_leafs_dtype_is_a_type_error_naming_the_leaf():
    carry = {"n": jnp.array(0, jnp.int32), "x": jnp.zeros(2, jnp.float32)}
    f, layout = flat.flat_recurrence(lambda c: {"n": c["n"] + 0.7, "x": c["x"]}, carry)
    with pytest.raises(TypeError, match=r"carry\['n'\]: expected dtype int32"):
        f(layout.pack(carry))
