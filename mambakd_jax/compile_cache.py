"""jax's persistent compilation cache, switched on for every entry point of the project.

A Mamba detector's train step takes minutes to compile on a laptop CPU; with the cache a re-run
(a resumed training, the evaluation after training, a second experiment seed, a test that repeats
another's shapes) loads the executable instead. Every step function is cacheable: nothing in them
uses host callbacks (jax never caches those).
"""

from __future__ import annotations

import os
import warnings
from typing import Optional

ENV = "MAMBAKD_XLA_CACHE"
DEFAULT_DIR = os.path.join(os.path.expanduser("~"), ".cache", "mambakd_jax", "xla")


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
  except Exception as e:  # a read-only home must not stop the run
    warnings.warn(f"persistent compilation cache disabled: {e}")
    return None
  return path
