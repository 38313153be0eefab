"""Ahead-of-time compiles of a run's jitted functions on background threads.

XLA:CPU compiles one executable on one core, and a Mamba detector's train step takes a minute or
more. A caller that knows the shapes of the functions it will call (the state from `jax.eval_shape`,
the batch of the first step, the validation frame) hands them to a `Precompiler`, whose worker
threads lower and compile them in the order given while the main thread does other work
(`pipeline.run` with `config.run.precompile`: beside the teacher's validation, then `wait()` before
training, since a train step ran ~2x slower with a compile beside it).

`Prepared(jitted)` is what the caller keeps instead of the jitted function. A call with announced
shapes waits for their background compile (never compiling them twice) and runs that compiled
executable; other shapes go through the jitted function, as plain jit. A background compile that
fails or was dropped is ignored: the call compiles (and raises) as it would have without it.
"""

from __future__ import annotations

import concurrent.futures as cf
import threading
import time
from typing import Any, Callable, Dict, Hashable, List, Optional, Tuple

import jax
import numpy as np

__all__ = ["Precompiler", "Prepared", "abstract", "shape_key"]


def abstract(tree: Any, sharding: Any = None) -> Any:
  """`tree` with every array leaf as a ShapeDtypeStruct (weak types kept), with `sharding` when given
  (else the leaf's own sharding, for jax arrays)."""

  def one(x):
    if isinstance(x, (jax.ShapeDtypeStruct, jax.Array)):
      shape, dtype, weak, sh = x.shape, x.dtype, getattr(x, "weak_type", False), x.sharding
    else:
      a = np.asarray(x)
      shape, dtype, weak, sh = a.shape, a.dtype, False, None
    return jax.ShapeDtypeStruct(shape, dtype, weak_type=weak, sharding=sharding if sharding is not None else sh)
  return jax.tree.map(one, tree)


def shape_key(args: Any) -> Hashable:
  """The tree structure, shapes and dtypes of `args`: which executable of one jitted function they select."""
  leaves, treedef = jax.tree.flatten(args)
  return treedef, tuple((tuple(np.shape(x)), str(x.dtype)) for x in leaves)


class Prepared:
  """A jitted function whose compiles for announced argument shapes run ahead (`Precompiler.prepare`)."""

  def __init__(self, jitted: Callable, name: str = ""):
    self.jitted = jitted
    self.name = name or getattr(jitted, "__name__", "fn")
    self._ready: Dict[Hashable, cf.Future] = {}   # shape key -> future of the compiled executable
    self._unkeyed: List[threading.Event] = []     # queued compiles whose shapes are not known yet
    self._lock = threading.Lock()

  def lower(self, *args, **kwargs):
    return self.jitted.lower(*args, **kwargs)

  def eval_shape(self, *args):
    return jax.eval_shape(self.jitted, *args)

  def _compiled_for(self, key: Hashable):
    with self._lock:
      fut, unkeyed = self._ready.get(key), list(self._unkeyed)
    if fut is None and unkeyed:   # a queued compile may be for these shapes: wait until it knows
      for ev in unkeyed:
        ev.wait()
      with self._lock:
        fut = self._ready.get(key)
    if fut is None:
      return None
    try:
      return fut.result()   # still compiling in the background: wait rather than compile twice
    except BaseException:   # dropped or failed: the jitted call compiles (and raises) itself
      return None

  def __call__(self, *args):
    if self._ready or self._unkeyed:
      key = shape_key(args)
      compiled = self._compiled_for(key)
      if compiled is not None:
        try:
          return compiled(*args)
        except TypeError:   # e.g. a weak type other than the announced one: plain jit instead
          with self._lock:
            self._ready.pop(key, None)
    return self.jitted(*args)


class Precompiler:
  """Background threads (`workers`) that compile `Prepared` functions for given argument shapes, in order.

  enabled False (or more than one process: every process would have to agree on what to compile):
  `prepare` does nothing and every function compiles on its first call, as without this class.
  """

  def __init__(self, enabled: bool = True, workers: int = 1):
    self.enabled = bool(enabled) and jax.process_count() == 1
    self._pool = (cf.ThreadPoolExecutor(max(1, int(workers)), thread_name_prefix="mambakd-compile")
                  if self.enabled else None)
    self._jobs: List[Tuple[threading.Event, threading.Event, cf.Future]] = []
    self.seconds: Dict[str, float] = {}

  def prepare(self, fn: Prepared, *args) -> Optional[cf.Future]:
    """Queues `fn.jitted.lower(*abstract(args)).compile()`; returns the future of the compiled
    executable (None when disabled). An argument may be a zero-argument callable: it is called on
    the worker thread (e.g. a `jax.eval_shape` of another function), so the main thread never waits
    for it; a call of `fn` meanwhile waits until the worker knows the shapes."""
    if not self.enabled or not isinstance(fn, Prepared):
      return None
    lazy = any(callable(a) for a in args)
    keyed, started = threading.Event(), threading.Event()
    result: cf.Future = cf.Future()

    def work():
      started.set()
      try:
        spec = abstract(tuple(a() if callable(a) else a for a in args))
        with fn._lock:
          if lazy:
            fn._ready.setdefault(shape_key(spec), result)
            fn._unkeyed.remove(keyed)
        keyed.set()
        t = time.perf_counter()
        compiled = fn.jitted.lower(*spec).compile()
        self.seconds[fn.name] = self.seconds.get(fn.name, 0.0) + time.perf_counter() - t
        result.set_result(compiled)
      except BaseException as e:  # the call that needs it compiles and raises itself
        result.set_exception(e)
      finally:
        with fn._lock:
          if keyed in fn._unkeyed:
            fn._unkeyed.remove(keyed)
        keyed.set()

    with fn._lock:
      if lazy:
        fn._unkeyed.append(keyed)
      else:
        key = shape_key(abstract(args))
        if key in fn._ready:
          return fn._ready[key]
        fn._ready[key] = result
    self._jobs.append((keyed, started, result))
    self._pool.submit(work)
    return result

  def wait(self) -> None:
    """Blocks until every queued compile has finished (or failed)."""
    cf.wait([r for _, _, r in self._jobs])

  def close(self) -> None:
    """Stops the worker; compiles not yet started are dropped (their calls compile normally)."""
    if self._pool is not None:
      self._pool.shutdown(wait=False, cancel_futures=True)
      for keyed, started, result in self._jobs:
        if not started.is_set():   # dropped: its calls compile themselves instead of waiting
          result.cancel()
          keyed.set()
