"""Orbax checkpoints of a `TrainState` plus JSON metadata (epoch, data-iterator position, ...).

Layout: `<directory>/<step>/{state/, meta/}`. Saves are atomic (orbax writes `<step>.orbax-checkpoint-tmp`
and renames it on commit), so a process killed mid-save leaves the previous checkpoints intact.

Integrity: every save records a SHA-256 of the state's array contents in its metadata (`checksum`).
`restore` walks the steps from newest to oldest; a step that fails to restore, whose checksum does not
match, or whose state holds non-finite values is moved aside to `<step>.corrupt` (kept for inspection,
never deleted) with a warning, and the previous step is tried. The moved step is then free to be
written again by the resumed run.

A checkpoint whose arrays have other names or shapes than the target (another model) is not damage:
`restore` raises `CheckpointMismatchError` naming the first differences and leaves the step in place.

Topology: restores always go into an explicit target (the caller's, or one built from the checkpoint's
own shapes on this process's first device), so a checkpoint written by a multi-process or sharded run
restores in a one-process tool.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import warnings
from typing import Any, Callable, Dict, List, Mapping, Optional, Tuple

import jax
import numpy as np
import orbax.checkpoint as ocp

log = logging.getLogger(__name__)

CHECKSUM_KEY = "checksum"


class CheckpointMismatchError(ValueError):
  """The checkpoint's arrays do not match the target's names / shapes / dtypes (another model)."""


class NoRestorableCheckpointError(RuntimeError):
  """Checkpoints exist but none of them restores (all were moved aside)."""


# ------------------------------------------------------------------------------------------ trees

def _key_name(k: Any) -> str:
  for attr in ("key", "name", "idx"):
    if hasattr(k, attr):
      return str(getattr(k, attr))
  return str(k)


def flat_leaves(tree: Any, is_leaf: Optional[Callable[[Any], bool]] = None) -> Dict[str, Any]:
  """{"a/b/0": leaf}: leaf paths named the same whether the tree is a dataclass, a namedtuple or the
  nested dicts / lists orbax restores without a target."""
  pairs, _ = jax.tree_util.tree_flatten_with_path(tree, is_leaf=is_leaf)
  return {"/".join(_key_name(k) for k in path): leaf for path, leaf in pairs}


def _host(x: Any) -> Optional[np.ndarray]:
  """The full value of `x` on this host, or None when it is sharded over other processes."""
  if isinstance(x, jax.Array):
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
      x = jax.random.key_data(x)
    if not x.is_fully_addressable:
      if not x.is_fully_replicated:
        return None
      x = x.addressable_data(0)
  return np.asarray(x)


def state_digest(tree: Any) -> Optional[str]:
  """SHA-256 over (path, dtype, shape, bytes) of every array leaf, in sorted path order.

  None when a leaf is sharded over other processes (no host holds the whole state).
  """
  h = hashlib.sha256()
  for path, leaf in sorted(flat_leaves(tree).items()):
    a = _host(leaf)
    if a is None:
      return None
    a = np.ascontiguousarray(a)
    h.update(f"{path}|{a.dtype.str}|{a.shape}|".encode())
    h.update(memoryview(a).cast("B"))
  return h.hexdigest()


def first_nonfinite(tree: Any) -> Optional[str]:
  """Path of the first floating leaf holding NaN / inf (None when all are finite or not on this host)."""
  for path, leaf in sorted(flat_leaves(tree).items()):
    a = _host(leaf)
    if a is not None and np.issubdtype(a.dtype, np.inexact) and not np.all(np.isfinite(a)):
      return path
  return None


def _is_array_md(x: Any) -> bool:
  return hasattr(x, "shape") and hasattr(x, "dtype")


def shape_table(tree: Any) -> Dict[str, Tuple[Tuple[int, ...], str]]:
  """{path: (shape, dtype name)} of the array leaves of a state, an abstract tree or orbax metadata."""
  out = {}
  for path, leaf in flat_leaves(tree, is_leaf=_is_array_md).items():
    if _is_array_md(leaf):
      out[path] = (tuple(int(s) for s in leaf.shape), np.dtype(leaf.dtype).name)
  return out


def structure_differences(expected: Mapping[str, Tuple], found: Mapping[str, Tuple], limit: int = 3) -> List[str]:
  """Human-readable differences between two `shape_table`s: other shapes first, then missing / extra
  arrays (at most `limit` named, plus a count)."""
  shape, missing, extra = [], [], []
  for p in sorted(set(expected) | set(found)):
    if p not in found:
      missing.append(f"{p} missing from the checkpoint")
    elif p not in expected:
      extra.append(f"{p} not in this model")
    elif expected[p] != found[p]:
      shape.append(f"{p} is {found[p][1]}{list(found[p][0])} in the checkpoint, {expected[p][1]}"
                   f"{list(expected[p][0])} here")
  diffs = shape + missing + extra
  if not diffs:
    return []
  head = f"{len(diffs)} arrays differ ({len(shape)} in shape / dtype, {len(missing)} missing, {len(extra)} extra)"
  return [head + ", e.g. " + diffs[0]] + diffs[1:limit]


def _local_sharding() -> jax.sharding.Sharding:
  return jax.sharding.SingleDeviceSharding(jax.local_devices()[0])


def _with_sharding(abstract: Any) -> Any:
  """Fills a missing sharding with this process's first device (never the writer's topology)."""
  def fill(x):
    if isinstance(x, jax.ShapeDtypeStruct) and x.sharding is None:
      return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=_local_sharding())
    return x
  return jax.tree.map(fill, abstract)


# ------------------------------------------------------------------------------------------ manager

class Checkpointer:
  """Keeps the last `keep` checkpoints, saving every `every_steps` steps (and when forced).

  Args:
    directory: checkpoint root (created if missing; made absolute).
    every_steps: save interval in steps (`maybe_save` ignores other steps unless forced).
    keep: number of checkpoints kept (>= 2 so that a corrupt newest one has a fallback).
    async_save: orbax asynchronous saving (call `wait()` / `close()` before reading them elsewhere).
  """

  def __init__(self, directory: str, every_steps: int = 1, keep: int = 3, async_save: bool = True):
    if every_steps < 1:
      raise ValueError(f"every_steps must be >= 1, got {every_steps}")
    if keep < 1:
      raise ValueError(f"keep must be >= 1, got {keep}")
    self.directory = os.path.abspath(os.fspath(directory))
    os.makedirs(self.directory, exist_ok=True)
    self.every_steps = int(every_steps)
    options = ocp.CheckpointManagerOptions(max_to_keep=int(keep), create=True,
                                           enable_async_checkpointing=async_save)
    self._mgr = ocp.CheckpointManager(
        self.directory, options=options, item_names=("state", "meta"),
        item_handlers={"state": ocp.StandardCheckpointHandler(), "meta": ocp.JsonCheckpointHandler()})

  def all_steps(self) -> list:
    return sorted(self._mgr.all_steps())

  def latest_step(self) -> Optional[int]:
    return self._mgr.latest_step()

  def save(self, step: int, state: Any, meta: Optional[Dict[str, Any]] = None) -> bool:
    """Saves now (unless `step` is already saved). Returns True when a save was started."""
    step = int(step)
    if step in self._mgr.all_steps():
      return False
    meta = dict(meta or {})
    meta.setdefault("step", step)
    digest = state_digest(state)
    if digest is not None:
      meta[CHECKSUM_KEY] = {"sha256": digest}
    args = ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta))
    return bool(self._mgr.save(step, args=args, force=True))

  def maybe_save(self, step: int, state: Any, meta: Optional[Dict[str, Any]] = None,
                 force: bool = False) -> bool:
    """Saves on every `every_steps`-th step, or any step when `force` (epoch ends, the last step)."""
    if force or int(step) % self.every_steps == 0:
      return self.save(step, state, meta)
    return False

  def state_metadata(self, step: int) -> Any:
    """Orbax tree metadata (names, shapes, dtypes) of the state saved at `step`."""
    md = self._mgr.item_metadata(int(step))["state"]
    if md is None:
      raise ValueError(f"step {step} has no state metadata")
    return getattr(md, "tree", md)

  def read_meta(self, step: int) -> Dict[str, Any]:
    """The JSON metadata of `step` (no arrays are read)."""
    r = self._mgr.restore(int(step), args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
    return dict(r["meta"])

  def newest_meta(self) -> Optional[Tuple[int, Dict[str, Any]]]:
    """(step, meta) of the newest step whose metadata reads, or None."""
    for step in sorted(self._mgr.all_steps(), reverse=True):
      try:
        return step, self.read_meta(step)
      except Exception:  # damaged: `restore` reports and moves it aside
        continue
    return None

  def _set_aside(self, step: int) -> Optional[str]:
    """Renames `<step>` to `<step>.corrupt` (process 0; kept for inspection). Returns the new path."""
    src = os.path.join(self.directory, str(step))
    if jax.process_index() != 0 or not os.path.isdir(src):
      return None
    dst, i = f"{src}.corrupt", 1
    while os.path.exists(dst):
      dst, i = f"{src}.corrupt{i}", i + 1
    try:
      os.rename(src, dst)
    except OSError as e:
      log.warning("could not move %s aside: %s", src, e)
      return None
    self._mgr.reload()
    return dst

  def _restore_step(self, step: int, abstract: Any) -> Tuple[Any, Dict[str, Any]]:
    found = self.state_metadata(step)
    if abstract is None:
      target = jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=_local_sharding()),
                            found, is_leaf=_is_array_md)
    else:
      diffs = structure_differences(shape_table(abstract), shape_table(found))
      if diffs:
        raise CheckpointMismatchError(
            f"checkpoint step {step} in {self.directory} holds different arrays than this model: "
            + "; ".join(diffs))
      target = abstract
    r = self._mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target),
                                                         meta=ocp.args.JsonRestore()))
    state, meta = r["state"], dict(r["meta"])
    want = (meta.get(CHECKSUM_KEY) or {}).get("sha256")
    if want is not None:
      got = state_digest(state)
      if got is not None and got != want:
        raise ValueError(f"content checksum mismatch (sha256 {got[:12]}..., saved {want[:12]}...)")
    bad = first_nonfinite(state)
    if bad is not None:
      raise ValueError(f"non-finite values in {bad}")
    return state, meta

  def restore(self, target: Any) -> Optional[Tuple[int, Any, Dict[str, Any]]]:
    """Restores the newest good checkpoint into the structure (and shardings) of `target`.

    `target` may hold arrays or `jax.ShapeDtypeStruct`s; leaves without a sharding are restored on
    this process's first device. `target=None` restores plain nested dicts of arrays on that device.

    Returns (step, state, meta), or None when there is no checkpoint at all. Raises
    CheckpointMismatchError when a checkpoint holds another model, RuntimeError when checkpoints
    exist but none of them restores (NoRestorableCheckpointError; all of them are then moved aside).
    """
    steps = sorted(self._mgr.all_steps(), reverse=True)
    if not steps:
      return None
    abstract = None if target is None else _with_sharding(jax.tree.map(ocp.utils.to_shape_dtype_struct, target))
    errors = []
    for step in steps:
      try:
        state, meta = self._restore_step(step, abstract)
        return step, state, meta
      except CheckpointMismatchError:
        raise
      except Exception as e:  # orbax raises ValueError / KeyError / OSError depending on the damage.
        moved = self._set_aside(step)
        where = f"moved to {os.path.basename(moved)}" if moved else "left in place"
        detail = " ".join(str(e).split())[:300]
        msg = (f"checkpoint step {step} in {self.directory} failed to restore ({type(e).__name__}: "
               f"{detail}); {where}, falling back to the previous one")
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
        log.warning(msg)
        errors.append(f"{step}: {type(e).__name__}")
    raise NoRestorableCheckpointError(f"no checkpoint in {self.directory} could be restored: {errors}")

  def wait(self) -> None:
    self._mgr.wait_until_finished()

  def close(self) -> None:
    self._mgr.wait_until_finished()
    self._mgr.close()

  def __enter__(self) -> "Checkpointer":
    return self

  def __exit__(self, *exc) -> None:
    self.close()


def _checkpoints_dir(ckpt_dir: str) -> str:
  if os.path.basename(os.path.normpath(ckpt_dir)) == "checkpoints":
    return ckpt_dir
  return os.path.join(ckpt_dir, "checkpoints")


def _detector_part(tree: Mapping[str, Any]) -> Dict[str, Any]:
  params = tree["params"]
  if isinstance(params, Mapping) and "detector" in params:
    params = params["detector"]
  v = {"params": params}
  if tree.get("batch_stats"):
    v["batch_stats"] = tree["batch_stats"]
  return v


def model_name(ckpt_dir: str) -> Optional[str]:
  """The config name recorded beside a checkpoint directory (`config.json` of its stage), if any."""
  d = os.path.dirname(os.path.normpath(_checkpoints_dir(ckpt_dir)))
  try:
    with open(os.path.join(d, "config.json")) as f:
      return str(json.load(f).get("name"))
  except (OSError, ValueError, AttributeError):
    return None


def restore_variables(ckpt_dir: str, expected: Any = None, expected_name: Optional[str] = None
                      ) -> Tuple[int, Dict[str, Any]]:
  """Detector variables of the newest good checkpoint in `ckpt_dir` (a workdir or its checkpoints/).

  Args:
    ckpt_dir: a stage directory or its `checkpoints/`.
    expected: optional variables tree (arrays or ShapeDtypeStructs) of the model that will use them;
      when given, a checkpoint of another model raises CheckpointMismatchError naming both models
      before any array is read.
    expected_name: the name of that model for the message (e.g. config.name).
  """
  d = _checkpoints_dir(ckpt_dir)
  if not os.path.isdir(d):
    raise ValueError(f"no checkpoints directory at {d}")
  ck = Checkpointer(d, async_save=False)
  try:
    if expected is not None:
      _check_model(ck, d, expected, expected_name)
    r = ck.restore(None)
  finally:
    ck.close()
  if r is None:
    raise ValueError(f"{d} holds no checkpoint")
  step, st, _ = r
  return step, _detector_part(st)


def _check_model(ck: Checkpointer, d: str, expected: Any, expected_name: Optional[str]) -> None:
  for step in reversed(ck.all_steps()):
    try:
      found = ck.state_metadata(step)
    except Exception:  # damaged step: restore() reports it
      continue
    found_vars = _detector_part(found)
    diffs = structure_differences(shape_table(expected), shape_table(found_vars))
    if diffs:
      have = model_name(d) or "another model"
      want = expected_name or "this config"
      raise CheckpointMismatchError(
          f"{d} holds a checkpoint of {have!r}, not of {want!r} (the model the config builds): "
          + "; ".join(diffs) + ". Pass the matching --config, or another --workdir")
    return
