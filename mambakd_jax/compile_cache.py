"""jax's persistent compilation cache, switched on for every entry point of the project.

A Mamba detector's train step takes minutes to compile on a laptop CPU; with the cache a re-run
(a resumed training, the evaluation after training, a second experiment seed, a test that repeats
another's shapes) loads the executable instead. Every step function is cacheable: nothing in them
uses host callbacks (jax never caches those).

Guarded bug: SIGSEGV (a stack overflow) while loading a large CPU executable from the cache.
jaxlib's CPU loader (observed with jaxlib 0.10.x) links a cached executable's object files - one
per kernel - recursively on a fixed-size XLA worker-thread stack (LLVM ORC
`RTDyldObjectLinkingLayer::emit -> ... -> ExecutionSession::lookup -> emit`), and a demo-scale
train step (4,790 kernels) overflows it, so every resumed run crashed. `ulimit -s` and a big-stack
Python thread do not help (the stack belongs to XLA's pool). `guard_oversized_entries` therefore
makes the cache neither write nor load a CPU entry with more than `MAX_OBJECTS` object files
(measured here: 3,002 loads; 3,416, the demo teacher's train step on 2026-12-22, and 4,790 crash);
those functions simply recompile in each process.

Where it applies: the CPU backend (entries of other backends go through jax's functions unchanged)
and jaxlib versions in `AFFECTED_JAXLIB` (0.10.x, where the crash was observed and jax's cache
functions were checked). Newer versions are not patched until checked (widen `AFFECTED_JAXLIB`
for one where the crash still happens and jax's cache functions are unchanged). The guarded read replaces jax 0.10's
`get_executable_and_time` with the same steps plus the object count between decompressing and
deserializing, so each entry is read from disk (and decompressed) once.
"""

from __future__ import annotations

import functools
import logging
import os
import re
import warnings
from typing import Callable, Optional, Tuple

ENV = "MAMBAKD_XLA_CACHE"
DEFAULT_DIR = os.path.join(os.path.expanduser("~"), ".cache", "mambakd_jax", "xla")
MAX_OBJECTS = 2500
AFFECTED_JAXLIB = ((0, 10), (0, 11))   # [first, end) (major, minor) of jaxlib the guard is installed for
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


def jaxlib_is_affected(version: Optional[str] = None) -> bool:
  """Whether jaxlib `version` (default: the installed one) is in `AFFECTED_JAXLIB`."""
  if version is None:
    import jaxlib
    version = jaxlib.__version__
  m = re.match(r"(\d+)\.(\d+)", version)
  if m is None:
    return False
  first, end = AFFECTED_JAXLIB
  return first <= (int(m.group(1)), int(m.group(2))) < end


def guard_oversized_entries(max_objects: int = MAX_OBJECTS) -> bool:
  """Makes jax's persistent cache skip CPU executables with more than `max_objects` object files,
  on write and on read (an entry written earlier is treated as a miss, not loaded).

  Installed only when `jaxlib_is_affected()`; wraps jax's cache read/write functions
  (jax._src.compilation_cache, the functions jax._src.compiler calls); idempotent. Returns False,
  changing nothing, for another jaxlib or a jax that lacks them."""
  if not jaxlib_is_affected():
    return False
  try:
    from jax._src import compilation_cache as cc
    read, write = cc.get_executable_and_time, cc.put_executable_and_time
    hooks = cc._get_cache, cc.decompress_executable, cc.extract_executable_and_time
  except (ImportError, AttributeError):
    warnings.warn("this jax has no hook for the oversized-executable guard; a cached large CPU "
                  "executable may crash the process when loaded (see mambakd_jax/compile_cache.py)")
    return False
  cc.get_executable_and_time = _guarded_read(getattr(read, "_unguarded", read), *hooks, max_objects)
  cc.put_executable_and_time = _guarded_write(getattr(write, "_unguarded", write), max_objects)
  return True


def _is_cpu(backend) -> bool:
  return getattr(backend, "platform", None) == "cpu"


def _load(backend, serialized: bytes, executable_devices, compile_options):
  """The loader that crashes on oversized executables (jaxlib 0.10.x, CPU)."""
  return backend.deserialize_executable(serialized, executable_devices, compile_options)


def _guarded_read(read: Callable, get_cache: Callable, decompress: Callable,
                  extract: Callable[[bytes], Tuple[bytes, int]], max_objects: int) -> Callable:
  """`read` (jax's get_executable_and_time) for other backends; on CPU its steps, reading the entry
  once: get, decompress, split off the compile time, count objects, then load or miss."""
  @functools.wraps(read)
  def guarded(cache_key, compile_options, backend, executable_devices):
    if not _is_cpu(backend):
      return read(cache_key, compile_options, backend, executable_devices)
    cache = get_cache(backend)
    blob = cache.get(cache_key) if cache is not None else None
    if blob is None:
      return None, None
    serialized, compile_time = extract(decompress(blob))
    n = object_count(serialized)
    if n > max_objects:
      _log.info("not loading cache entry %s: %d object files > %d", cache_key, n, max_objects)
      return None, None
    return _load(backend, serialized, executable_devices, compile_options), compile_time
  guarded._unguarded = read
  return guarded


def _guarded_write(write: Callable, max_objects: int) -> Callable:
  @functools.wraps(write)
  def guarded(cache_key, module_name, executable, backend, compile_time):
    if not _is_cpu(backend):
      return write(cache_key, module_name, executable, backend, compile_time)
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
