"""jax's persistent compilation cache, switched on for every entry point of the project.

A Mamba detector's train step takes minutes to compile on a laptop CPU; with the cache a re-run
(a resumed training, the evaluation after training, a second experiment seed, a test that repeats
another's shapes) loads the executable instead. Every step function is cacheable: nothing in them
uses host callbacks (jax never caches those).

Guarded bug: SIGSEGV (a stack overflow) while loading a CPU executable from the cache. jaxlib's CPU
loader (observed with jaxlib 0.10.x) links a cached executable's object files - one per kernel - on
a 2 MiB XLA worker-thread stack, and each object file that references an outside symbol (a libm
function such as `cosf`, `memcpy`) starts a nested symbol lookup that links the next pending object
inside it (LLVM ORC `RTDyldObjectLinkingLayer::emit -> RuntimeDyldImpl::finalizeAsync ->
ExecutionSession::lookup -> dispatchOutstandingMUs -> emit`: a gdb backtrace of the crash holds ~1,000
such levels in the 2 MiB). The depth is set by those *linked* object files, not by all of them: measured
on the demo teacher (2026-12-22), its train step cut into forward and backward-and-update executables
(a prototype) crashed on every load of the second one, 1,093 linked of 1,653 objects, while the whole
train step, 50 linked of 3,416 objects, loads. `ulimit -s` and a big-stack Python
thread do not help (the stack belongs to XLA's pool). `guard_oversized_entries` therefore makes the
cache neither write nor load a CPU entry with more than `MAX_LINKED_OBJECTS` linked object files;
those functions recompile in each process. (The 1,093 came from the optimizer: XLA copied the
schedule's scalar cos into each of ~1,000 per-leaf kernels; `train/optim.py` indexes tables instead.)

Where it applies: the CPU backend (entries of other backends go through jax's functions unchanged)
and jaxlib versions in `AFFECTED_JAXLIB` (0.10.x, where the crash was observed and jax's cache
functions were checked). Newer versions are not patched until checked (widen `AFFECTED_JAXLIB`
for one where the crash still happens and jax's cache functions are unchanged). The guarded read replaces jax 0.10's
`get_executable_and_time` with the same steps plus the linked-object count between decompressing and
deserializing, so each entry is read from disk (and decompressed) once.
"""

from __future__ import annotations

import functools
import logging
import os
import re
import struct
import warnings
from typing import Callable, Optional, Tuple

ENV = "MAMBAKD_XLA_CACHE"
DEFAULT_DIR = os.path.join(os.path.expanduser("~"), ".cache", "mambakd_jax", "xla")
MAX_LINKED_OBJECTS = 400   # half the ~1,000 levels a 2 MiB stack holds
AFFECTED_JAXLIB = ((0, 10), (0, 11))   # [first, end) (major, minor) of jaxlib the guard is installed for
_ELF_MAGIC = b"\x7fELF"
_SHT_SYMTAB = 2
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


def _has_undefined_symbol(blob: bytes, off: int) -> bool:
  """Whether the ELF64 little-endian object at `blob[off:]` has a named undefined symbol in its
  symbol table (raises struct.error / IndexError / ValueError on a truncated or foreign image)."""
  if blob[off + 4] != 2 or blob[off + 5] != 1:   # ELFCLASS64, ELFDATA2LSB
    raise ValueError("not an ELF64 little-endian object")
  shoff, = struct.unpack_from("<Q", blob, off + 0x28)
  shentsize, shnum = struct.unpack_from("<HH", blob, off + 0x3A)
  sections = [struct.unpack_from("<IIQQQQIIQQ", blob, off + shoff + k * shentsize) for k in range(shnum)]
  for _, kind, _, _, sym_off, sym_size, _, _, _, entsize in sections:
    if kind != _SHT_SYMTAB:
      continue
    entsize = entsize or 24   # sizeof(Elf64_Sym)
    for k in range(sym_size // entsize):
      name, _, _, shndx = struct.unpack_from("<IBBH", blob, off + sym_off + k * entsize)
      if name and shndx == 0:   # SHN_UNDEF
        return True
  return False


def linked_object_count(serialized_executable: bytes) -> int:
  """Object files inside a serialized executable that reference a symbol defined elsewhere (these
  set the depth of the recursive link that loads it); an image that cannot be read counts as one."""
  n, i = 0, serialized_executable.find(_ELF_MAGIC)
  while i >= 0:
    try:
      n += _has_undefined_symbol(serialized_executable, i)
    except (struct.error, IndexError, ValueError):
      n += 1
    i = serialized_executable.find(_ELF_MAGIC, i + 4)
  return n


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


def guard_oversized_entries(max_linked: int = MAX_LINKED_OBJECTS) -> bool:
  """Makes jax's persistent cache skip CPU executables with more than `max_linked` linked object
  files (`linked_object_count`), on write and on read (an entry written earlier is treated as a
  miss, not loaded).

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
  cc.get_executable_and_time = _guarded_read(getattr(read, "_unguarded", read), *hooks, max_linked)
  cc.put_executable_and_time = _guarded_write(getattr(write, "_unguarded", write), max_linked)
  return True


def _is_cpu(backend) -> bool:
  return getattr(backend, "platform", None) == "cpu"


def _load(backend, serialized: bytes, executable_devices, compile_options):
  """The loader that crashes on oversized executables (jaxlib 0.10.x, CPU)."""
  return backend.deserialize_executable(serialized, executable_devices, compile_options)


def _guarded_read(read: Callable, get_cache: Callable, decompress: Callable,
                  extract: Callable[[bytes], Tuple[bytes, int]], max_linked: int) -> Callable:
  """`read` (jax's get_executable_and_time) for other backends; on CPU its steps, reading the entry
  once: get, decompress, split off the compile time, count linked objects, then load or miss."""
  @functools.wraps(read)
  def guarded(cache_key, compile_options, backend, executable_devices):
    if not _is_cpu(backend):
      return read(cache_key, compile_options, backend, executable_devices)
    cache = get_cache(backend)
    blob = cache.get(cache_key) if cache is not None else None
    if blob is None:
      return None, None
    serialized, compile_time = extract(decompress(blob))
    n = linked_object_count(serialized)
    if n > max_linked:
      _log.info("not loading cache entry %s: %d linked object files > %d", cache_key, n, max_linked)
      return None, None
    return _load(backend, serialized, executable_devices, compile_options), compile_time
  guarded._unguarded = read
  return guarded


def _guarded_write(write: Callable, max_linked: int) -> Callable:
  @functools.wraps(write)
  def guarded(cache_key, module_name, executable, backend, compile_time):
    if not _is_cpu(backend):
      return write(cache_key, module_name, executable, backend, compile_time)
    try:
      n = linked_object_count(executable.serialize())
    except Exception:   # cannot tell: let jax decide as before
      n = 0
    if n > max_linked:
      _log.info("not caching %s: %d linked object files > %d", module_name, n, max_linked)
      return None
    return write(cache_key, module_name, executable, backend, compile_time)
  guarded._unguarded = write
  return guarded
