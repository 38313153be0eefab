"""jax's persistent compilation cache, switched on for every entry point of the project.

A Mamba detector's train step takes minutes to compile on a laptop CPU; with the cache a re-run
(a resumed training, the evaluation after training, a second experiment seed, a test that repeats
another's shapes) loads the executable instead. Every step function is cacheable: nothing in them
uses host callbacks (jax never caches those).

Oversized executables are kept out of it. jaxlib's CPU loader (0.10.x) links a cached executable's
object files - one per kernel - recursively on a fixed-size XLA worker-thread stack (LLVM ORC
`RTDyldObjectLinkingLayer::emit -> ... -> ExecutionSession::lookup -> emit`), and a demo-scale
train step (4,790 kernels) overflows it: the process dies with SIGSEGV while loading, so every
resumed run crashed. `ulimit -s` and a big-stack Python thread do not help (the stack belongs to
XLA's pool). `guard_oversized_entries` therefore neither writes nor loads an entry with more than
`MAX_OBJECTS` object files (measured here: 3,002 loads, 4,790 crashes); those functions simply
recompile in each process.
"""

from __future__ import annotations

import functools
import logging
import os
import warnings
from typing import Callable, Optional

ENV = "MAMBAKD_XLA_CACHE"
DEFAULT_DIR = os.path.join(os.path.expanduser("~"), ".cache", "mambakd_jax", "xla")
MAX_OBJECTS = 2500
_ELF_MAGIC = b"\x7fELF"
_log = logging.getLogger(__name__)


def enable_compilation_cache(path: Optional[str] = None) -> Optional[str]:
  """Points jax at a persistent cache directory: `path`, else $MAMBAKD_XLA_CACHE, else
  ~/.cache/mambakd_jax/xla ("" in the variable disables it). Returns the directory or None."""
  import jax
  if path is None:
    path = os.environ.get(ENV, DEFAULT_DIR)
  if not path:
    return None
  try:
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    guard_oversized_entries()
  except Exception as e:  # a read-only home must not stop the run
    warnings.warn(f"persistent compilation cache disabled: {e}")
    return None
  return path


def object_count(serialized_executable: bytes) -> int:
  """Object files (ELF images, one per XLA:CPU kernel) inside a serialized executable."""
  return serialized_executable.count(_ELF_MAGIC)


def guard_oversized_entries(max_objects: int = MAX_OBJECTS) -> bool:
  """Makes jax's persistent cache skip executables with more than `max_objects` object files, on
  write and on read (an entry written by an older version is treated as a miss, not loaded).

  Wraps jax's cache read/write functions (jax._src.compilation_cache, the functions
  jax._src.compiler calls); idempotent. Returns False, changing nothing, if this jax lacks them."""
  try:
    from jax._src import compilation_cache as cc
    read, write = cc.get_executable_and_time, cc.put_executable_and_time
    get_cache, decompress = cc._get_cache, cc.decompress_executable
  except (ImportError, AttributeError):
    warnings.warn("this jax has no hook for the oversized-executable guard; a cached large CPU "
                  "executable may crash the process when loaded (see mambakd_jax/compile_cache.py)")
    return False
  cc.get_executable_and_time = _guarded_read(getattr(read, "_unguarded", read), get_cache,
                                             decompress, max_objects)
  cc.put_executable_and_time = _guarded_write(getattr(write, "_unguarded", write), max_objects)
  return True


def _guarded_read(read: Callable, get_cache: Callable, decompress: Callable, max_objects: int) -> Callable:
  @functools.wraps(read)
  def guarded(cache_key, compile_options, backend, executable_devices):
    cache = get_cache(backend)
    blob = cache.get(cache_key) if cache is not None else None
    if blob is not None:
      n = object_count(decompress(blob))
      if n > max_objects:
        _log.info("not loading cache entry %s: %d object files > %d", cache_key, n, max_objects)
        return None, None
    return read(cache_key, compile_options, backend, executable_devices)
  guarded._unguarded = read
  return guarded


def _guarded_write(write: Callable, max_objects: int) -> Callable:
  @functools.wraps(write)
  def guarded(cache_key, module_name, executable, backend, compile_time):
    try:
      n = object_count(executable.serialize())
    except Exception:   # cannot tell: let jax decide as before
      n = 0
    if n > max_objects:
      _log.info("not caching %s: %d object files > %d", module_name, n, max_objects)
      return None
    return write(cache_key, module_name, executable, backend, compile_time)
  guarded._unguarded = write
  return guarded
