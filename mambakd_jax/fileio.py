"""Atomic file writes: the content goes to a temporary file beside the target, renamed into place,
so a reader (or a run killed mid-write) never sees a half-written file."""

from __future__ import annotations

import contextlib
import json
import os
from typing import Any, Iterator

__all__ = ["atomic_path", "write_json"]


@contextlib.contextmanager
def atomic_path(path: str) -> Iterator[str]:
  """Yields a temporary path; on success it replaces `path`, on error it is removed."""
  d = os.path.dirname(os.path.abspath(path))
  os.makedirs(d, exist_ok=True)
  base, ext = os.path.splitext(os.path.basename(path))
  tmp = os.path.join(d, f".{base}.{os.getpid()}.tmp{ext}")  # same extension: savefig picks the format
  try:
    yield tmp
    os.replace(tmp, path)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)


def write_json(path: str, obj: Any, **dump_kwargs) -> str:
  """json.dump(obj) to `path` atomically; returns the path."""
  with atomic_path(path) as tmp:
    with open(tmp, "w") as f:
      json.dump(obj, f, **dump_kwargs)
  return path
