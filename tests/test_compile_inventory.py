"""``benchmarks/compile_inventory.py`` reads the compile times JAX records in its persistent cache:
entries written as JAX writes them (``compilation_cache.put_executable_and_time``: the executable
and its compile time combined, then compressed) come back with their times, grouped by program
name; an entry that cannot be read is counted, and files that are not cache entries are left out."""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from jax._src import compilation_cache as cc  # noqa: E402

from benchmarks import compile_inventory  # noqa: E402

HASH = "0" * 63


def _entry(folder, name, i, seconds):
    blob = cc.compress_executable(cc.combine_executable_and_time(b"not an executable", seconds))
    (folder / f"{name}-{HASH}{i}-cache").write_bytes(blob)


def test_inventory_returns_each_entrys_recorded_seconds_and_name(tmp_path):
    _entry(tmp_path, "jit_run", 1, 24)
    _entry(tmp_path, "jit_run", 2, 18)
    _entry(tmp_path, "jit_gather", 3, 0)
    rows, bad = compile_inventory.inventory(str(tmp_path))
    assert bad == 0
    assert sorted(rows) == [(0.0, "jit_gather"), (18.0, "jit_run"), (24.0, "jit_run")]


def test_main_sums_by_name_and_reports_a_missing_folder(tmp_path, capsys):
    _entry(tmp_path, "jit_run", 1, 24)
    _entry(tmp_path, "jit_run", 2, 18)
    (tmp_path / "not-a-cache-entry.txt").write_text("ignored")
    (tmp_path / f"jit_broken-{HASH}9-cache").write_bytes(b"truncated")
    assert compile_inventory.main([str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "2 programs, 42 s" in out
    assert "(1 entries could not be read)" in out
    assert ">= 5 s: 2 programs, 42 s" in out
    assert compile_inventory.main([str(tmp_path / "missing")]) == 2
    assert "is not a folder" in capsys.readouterr().err
