"""Orbax checkpoints of a `TrainState` plus JSON metadata (epoch, data-iterator position, ...).

Layout: `<directory>/<step>/{state/, meta/}`. Saves are atomic (orbax writes `<step>.orbax-checkpoint-tmp`
and renames it on commit), so a process killed mid-save leaves the previous checkpoints intact.
`latest_step()` does not detect a corrupted committed step, therefore `restore` walks the steps from
newest to oldest and falls back (with a warning) past any step that fails to restore.
"""

from __future__ import annotations

import logging
import os
import warnings
from typing import Any, Dict, Mapping, Optional, Tuple

import jax
import orbax.checkpoint as ocp

log = logging.getLogger(__name__)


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
    self._mgr = ocp.CheckpointManager(self.directory, options=options, item_names=("state", "meta"))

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
    args = ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta))
    return bool(self._mgr.save(step, args=args, force=True))

  def maybe_save(self, step: int, state: Any, meta: Optional[Dict[str, Any]] = None,
                 force: bool = False) -> bool:
    """Saves on every `every_steps`-th step, or any step when `force` (epoch ends, the last step)."""
    if force or int(step) % self.every_steps == 0:
      return self.save(step, state, meta)
    return False

  def restore(self, target: Any) -> Optional[Tuple[int, Any, Dict[str, Any]]]:
    """Restores the newest good checkpoint into the structure (and shardings) of `target`.

    `target=None` restores plain nested dicts of arrays (no structure needed, e.g. for export).

    Returns (step, state, meta), or None when there is no checkpoint at all. Raises RuntimeError when
    checkpoints exist but none of them restores.
    """
    steps = sorted(self._mgr.all_steps(), reverse=True)
    if not steps:
      return None
    abstract = None if target is None else jax.tree.map(ocp.utils.to_shape_dtype_struct, target)
    errors = []
    for step in steps:
      try:
        state_arg = ocp.args.StandardRestore() if abstract is None else ocp.args.StandardRestore(abstract)
        r = self._mgr.restore(step, args=ocp.args.Composite(state=state_arg, meta=ocp.args.JsonRestore()))
        return step, r["state"], dict(r["meta"])
      except Exception as e:  # orbax raises ValueError / KeyError / OSError depending on the damage.
        msg = f"checkpoint step {step} in {self.directory} failed to restore ({type(e).__name__}: {e}); " \
              "falling back to the previous one"
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
        log.warning(msg)
        errors.append(f"{step}: {type(e).__name__}")
    raise RuntimeError(f"no checkpoint in {self.directory} could be restored: {errors}")

  def wait(self) -> None:
    self._mgr.wait_until_finished()

  def close(self) -> None:
    self._mgr.wait_until_finished()
    self._mgr.close()

  def __enter__(self) -> "Checkpointer":
    return self

  def __exit__(self, *exc) -> None:
    self.close()


def restore_variables(ckpt_dir: str) -> Tuple[int, Dict[str, Any]]:
  """Detector variables of the newest good checkpoint in `ckpt_dir` (a workdir or its checkpoints/)."""
  d = ckpt_dir if os.path.basename(os.path.normpath(ckpt_dir)) == "checkpoints" else os.path.join(ckpt_dir, "checkpoints")
  if not os.path.isdir(d):
    raise ValueError(f"no checkpoints directory at {d}")
  ck = Checkpointer(d, async_save=False)
  try:
    r = ck.restore(None)
  finally:
    ck.close()
  if r is None:
    raise ValueError(f"{d} holds no checkpoint")
  step, st, _ = r
  params = st["params"]
  if isinstance(params, Mapping) and "detector" in params:
    params = params["detector"]
  v = {"params": params}
  if st.get("batch_stats"):
    v["batch_stats"] = st["batch_stats"]
  return step, v
