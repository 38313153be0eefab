"""Atomic writes: the target is replaced whole or left as it was."""

import json
import os

import pytest

from mambakd_jax import fileio


def test_write_json_replaces_whole_file(tmp_path):
  p = tmp_path / "sub" / "x.json"
  fileio.write_json(str(p), {"a": 1}, indent=2)
  assert json.loads(p.read_text()) == {"a": 1}
  fileio.write_json(str(p), {"b": [1, 2]})
  assert json.loads(p.read_text()) == {"b": [1, 2]}
  assert sorted(os.listdir(p.parent)) == ["x.json"]   # no temporary file left


def test_failed_write_keeps_the_old_file(tmp_path):
  p = tmp_path / "x.json"
  fileio.write_json(str(p), {"old": True})
  with pytest.raises(TypeError):
    fileio.write_json(str(p), {"bad": object()})     # not JSON-serialisable, fails mid-write
  assert json.loads(p.read_text()) == {"old": True}
  assert os.listdir(tmp_path) == ["x.json"]


def test_atomic_path_keeps_the_extension(tmp_path):
  with fileio.atomic_path(str(tmp_path / "curve.png")) as tmp:
    assert tmp.endswith(".png") and os.path.dirname(tmp) == str(tmp_path)
    open(tmp, "wb").write(b"png")
  assert (tmp_path / "curve.png").read_bytes() == b"png"
