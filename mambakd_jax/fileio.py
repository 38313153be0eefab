"""Atomic file writes: the content goes to a temporary file beside the target, renamed into place,
so a reader (or a run killed mid-write) never sees a half-written file; and `build_dir_locked`, the
same for a whole directory built once by one of several processes (generated datasets)."""

from __future__ import annotations

import contextlib
import json
import os
from typing import Any, Callable, Iterator

__all__ = ["atomic_path", "write_json", "build_dir_locked", "LOCK_TIMEOUT_ENV"]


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


LOCK_TIMEOUT_ENV = "MAMBAKD_DATA_LOCK_TIMEOUT"   # seconds to wait for another host's build
_LOCK_POLL_S = 0.2


def _lock_owner_gone(lock: str) -> bool:
  """True when `lock` was taken by a process of this host that no longer runs."""
  import socket
  try:
    with open(lock) as f:
      host, pid = f.read().split()[:2]
    if host != socket.gethostname():
      return False
    os.kill(int(pid), 0)
  except ProcessLookupError:
    return True
  except (OSError, ValueError):   # unreadable (being written) or not ours to signal: still held
    return False
  return False


def build_dir_locked(root: str, ready: Callable[[], bool], build: Callable[[str], None]) -> None:
  """Builds the directory `root` once for every process sharing it.

  Until `ready()` is true: the process that creates `<root>.lock` first calls `build(tmp)` on a
  directory beside `root` and renames it into place (a stale `root` is moved aside first, then
  deleted), so no reader ever sees a half-written directory; the others wait. A lock left by a dead
  process of this host is taken over; one of another host is waited for up to
  $MAMBAKD_DATA_LOCK_TIMEOUT seconds (default 3600), then TimeoutError.
  """
  import shutil
  import socket
  import time
  lock = f"{root}.lock"
  timeout = float(os.environ.get(LOCK_TIMEOUT_ENV, "3600"))
  deadline = time.monotonic() + timeout
  os.makedirs(os.path.dirname(os.path.abspath(root)) or ".", exist_ok=True)
  while not ready():
    try:
      fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
      if _lock_owner_gone(lock):
        try:
          os.remove(lock)
        except FileNotFoundError:
          pass
      elif time.monotonic() > deadline:
        raise TimeoutError(f"waited {timeout:.0f}s for another process to generate {root} (lock {lock}); "
                           f"delete the lock if no process is generating it") from None
      else:
        time.sleep(_LOCK_POLL_S)
      continue
    try:
      os.write(fd, f"{socket.gethostname()} {os.getpid()}\n".encode())
      os.close(fd)
      if ready():   # finished while we were taking the lock
        return
      tmp = f"{root}.tmp-{os.getpid()}"
      shutil.rmtree(tmp, ignore_errors=True)
      build(tmp)
      old = None
      if os.path.exists(root):
        old = f"{root}.old-{os.getpid()}"
        os.replace(root, old)
      os.replace(tmp, root)
      if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    finally:
      try:
        os.remove(lock)
      except FileNotFoundError:
        pass
    return
