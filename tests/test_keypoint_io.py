"""Atomic writes (renders' cache, weights, checkpoints): what must hold."""

import numpy as np
import pytest

from keypoint_net._io import atomic_write


def test_atomic_write_leaves_only_the_file(tmp_path):
    path = tmp_path / "shard_00000.npz"
    atomic_write(path, lambda tmp: np.savez_compressed(tmp, x=np.arange(3)))
    assert [p.name for p in tmp_path.iterdir()] == ["shard_00000.npz"]
    with np.load(path) as z:
        np.testing.assert_array_equal(z["x"], np.arange(3))


def test_a_concurrent_writer_of_the_same_file_does_not_break_the_other(tmp_path):
    # Writer B writes the whole file while writer A is between its write and its rename (as two
    # processes rendering the same cached dataset do); with one fixed temporary name, B renamed
    # A's file away and A's rename raised FileNotFoundError.
    path = tmp_path / "meta.json"

    def writer_a(tmp):
        tmp.write_text("A")
        atomic_write(path, lambda t: t.write_text("B"))

    atomic_write(path, writer_a)
    assert path.read_text() == "A"
    assert [p.name for p in tmp_path.iterdir()] == ["meta.json"]


def test_a_failed_write_keeps_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "weights.npz"
    path.write_bytes(b"old")

    def fails(tmp):
        tmp.write_bytes(b"half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, fails)
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["weights.npz"]
