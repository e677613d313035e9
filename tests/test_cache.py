"""``jaxvs.cache``: one folder, ``$JAXVS_CACHE_DIR`` (default ``~/.cache/jaxvs``), holds the
compiled programs (``xla/``) and the keypoint renders (``keypoints/``); ``jaxvs cache`` shows and
clears it."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from jaxvs import cache, cli
from keypoint_net import pipeline


def test_the_cache_lives_under_jaxvs_cache_dir_or_the_users_cache_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXVS_CACHE_DIR", str(tmp_path / "c"))
    assert cache.root() == tmp_path / "c"
    assert cache.path("xla") == tmp_path / "c" / "xla"
    assert pipeline.cache_dir() == tmp_path / "c" / "keypoints"  # the renders follow it
    monkeypatch.delenv("JAXVS_CACHE_DIR")
    assert cache.root() == Path.home() / ".cache" / "jaxvs"


def test_an_unknown_kind_is_refused_and_nothing_is_deleted(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXVS_CACHE_DIR", str(tmp_path))
    (tmp_path / "xla").mkdir()
    with pytest.raises(ValueError, match="kind"):
        cache.path("renders")
    with pytest.raises(ValueError, match="kind"):
        cache.clear(["xla", "renders"])
    assert (tmp_path / "xla").is_dir()


def test_usage_counts_the_bytes_of_each_part_and_clear_deletes_only_those_named(
    tmp_path, monkeypatch
):
    monkeypatch.setenv("JAXVS_CACHE_DIR", str(tmp_path))
    (tmp_path / "xla" / "sub").mkdir(parents=True)
    (tmp_path / "xla" / "sub" / "a").write_bytes(b"x" * 100)
    (tmp_path / "xla" / "b").write_bytes(b"x" * 20)
    (tmp_path / "keypoints").mkdir()
    (tmp_path / "keypoints" / "c").write_bytes(b"x" * 7)
    assert cache.usage() == {"xla": 120, "keypoints": 7}
    assert cache.clear(["keypoints"]) == [tmp_path / "keypoints"]
    assert cache.usage() == {"xla": 120, "keypoints": 0}
    assert cache.clear() == [tmp_path / "xla"]
    assert cache.clear() == []


def test_jaxvs_cache_prints_the_folder_and_clears_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("JAXVS_CACHE_DIR", str(tmp_path))
    (tmp_path / "xla").mkdir()
    (tmp_path / "xla" / "p").write_bytes(b"x" * (3 << 20))
    assert cli.main(["cache"]) == 0
    out = capsys.readouterr().out
    assert str(tmp_path) in out and "3.0 MiB" in out.splitlines()[1]
    assert cli.main(["cache", "--clear", "bogus"]) == 2
    assert "kind must be one of" in capsys.readouterr().err
    assert cli.main(["cache", "--clear"]) == 0
    assert not (tmp_path / "xla").exists()


_ENABLE = """
import jax
from jaxvs import cache
print(cache.enable(), jax.config.jax_compilation_cache_dir,
      jax.config.jax_persistent_cache_min_compile_time_secs)
"""


def test_enable_points_jaxs_persistent_cache_at_the_xla_folder(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    env["JAXVS_CACHE_DIR"] = str(tmp_path)
    r = subprocess.run([sys.executable, "-c", _ENABLE], env=env, capture_output=True, text=True,
                       timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == [str(tmp_path / "xla")] * 2 + ["1.0"]
    assert (tmp_path / "xla").is_dir()


def test_enable_refuses_a_negative_minimum_compile_time():
    with pytest.raises(ValueError, match="min_compile_seconds"):
        cache.enable(-1.0)
