"""Metric logging: TensorBoard event files (tensorboardX, no TensorFlow), a JSONL file, progress bars,
one-line epoch summaries and the validation-mAP curve PNG."""

from __future__ import annotations

import json
import logging as _pylogging
import math
import os
import sys
import time
from typing import Any, Dict, List, Mapping, Optional

import numpy as np

from mambakd_jax import fileio

log = _pylogging.getLogger("mambakd_jax.train")


def _scalar(v: Any) -> Optional[float]:
  try:
    a = np.asarray(v)
  except Exception:
    return None
  if a.size != 1 or not np.issubdtype(a.dtype, np.number) and a.dtype != bool:
    return None
  return float(a.reshape(()))


def scalars(metrics: Mapping[str, Any]) -> Dict[str, float]:
  """Flattens nested metric dicts ("a/b") and keeps scalar numbers only."""
  out = {}
  for k, v in metrics.items():
    if isinstance(v, Mapping):
      for k2, v2 in scalars(v).items():
        out[f"{k}/{k2}"] = v2
    else:
      s = _scalar(v)
      if s is not None:
        out[k] = s
  return out


class MetricLogger:
  """Writes `<logdir>/metrics.jsonl` and TensorBoard events under `<logdir>/tb`.

  Only process 0 writes. `write(step, metrics, prefix)` logs scalars; `write_epoch` prints a summary line.
  """

  def __init__(self, logdir: str, enable_tensorboard: bool = True):
    import jax
    self.logdir = os.fspath(logdir)
    self.active = jax.process_index() == 0
    self._tb = None
    if self.active:
      os.makedirs(self.logdir, exist_ok=True)
      self._jsonl = open(os.path.join(self.logdir, "metrics.jsonl"), "a", encoding="utf-8")
      if enable_tensorboard:
        from tensorboardX import SummaryWriter
        self._tb = SummaryWriter(logdir=os.path.join(self.logdir, "tb"))

  def write(self, step: int, metrics: Mapping[str, Any], prefix: str = "train") -> Dict[str, float]:
    vals = scalars(metrics)
    if not self.active:
      return vals
    rec = {"step": int(step), "split": prefix, "time": round(time.time(), 3)}
    rec.update({k: (v if math.isfinite(v) else str(v)) for k, v in vals.items()})
    self._jsonl.write(json.dumps(rec) + "\n")
    self._jsonl.flush()
    if self._tb is not None:
      for k, v in vals.items():
        if math.isfinite(v):
          self._tb.add_scalar(f"{prefix}/{k}", v, int(step))
    return vals

  def write_epoch(self, epoch: int, num_epochs: int, step: int, means: Mapping[str, float], seconds: float,
                  extra: Optional[Mapping[str, float]] = None) -> str:
    """Logs the epoch means and prints one summary line (stderr)."""
    parts = [f"epoch {epoch + 1}/{num_epochs}", f"step {step}"]
    keys = [k for k in ("loss", "loss_gt", "kd_feat", "kd_head", "lr", "grad_norm") if k in means]
    parts += [f"{k} {means[k]:.4g}" for k in keys]
    for k, v in (extra or {}).items():
      parts.append(f"{k} {v:.4f}")
    parts.append(f"{seconds:.1f}s")
    line = " | ".join(parts)
    if self.active:
      self.write(step, dict(means, **(extra or {})), prefix="epoch")
      print(line, file=sys.stderr, flush=True)
    return line

  def close(self) -> None:
    if self.active:
      self._jsonl.close()
      if self._tb is not None:
        self._tb.close()


class MeanAccumulator:
  """Running means of scalar metrics over an epoch."""

  def __init__(self):
    self.sums: Dict[str, float] = {}
    self.counts: Dict[str, int] = {}

  def add(self, vals: Mapping[str, float]) -> None:
    for k, v in vals.items():
      if math.isfinite(v):
        self.sums[k] = self.sums.get(k, 0.0) + v
        self.counts[k] = self.counts.get(k, 0) + 1

  def means(self) -> Dict[str, float]:
    return {k: self.sums[k] / self.counts[k] for k in self.sums}


def progress(total: int, initial: int = 0, desc: str = "train", disable: Optional[bool] = None):
  """A tqdm bar with ETA (stderr); disabled when not on process 0 or MAMBAKD_NO_PROGRESS is set."""
  import jax
  from tqdm.auto import tqdm
  if disable is None:
    disable = jax.process_index() != 0 or bool(os.environ.get("MAMBAKD_NO_PROGRESS"))
  return tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True, disable=disable,
              file=sys.stderr, mininterval=1.0)


def plot_val_curve(history: List[Dict[str, float]], path: str, title: str = "validation") -> Optional[str]:
  """Writes the validation mAP (and NDS) curve over epochs to `path` (PNG). Returns the path.

  `history`: [{"epoch": e, "mAP": m, "NDS": n}, ...]. Uses `mambakd_jax.eval.plots` when it offers
  `plot_validation_curve`, else matplotlib directly.
  """
  if not history:
    return None
  try:
    from mambakd_jax.eval import plots
    fn = getattr(plots, "plot_validation_curve", None)
  except Exception:
    fn = None
  if fn is not None:
    try:
      fn(history, path, title=title)
      return path
    except TypeError:
      pass
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  ep = [h["epoch"] for h in history]
  fig, ax = plt.subplots(figsize=(5, 3.5), dpi=120)
  ax.plot(ep, [h.get("mAP", float("nan")) for h in history], "o-", label="mAP")
  if any("NDS" in h for h in history):
    ax.plot(ep, [h.get("NDS", float("nan")) for h in history], "s--", label="NDS")
  ax.set_xlabel("epoch")
  ax.set_ylabel("score")
  ax.set_title(title)
  ax.grid(alpha=0.3)
  ax.legend()
  fig.tight_layout()
  with fileio.atomic_path(path) as tmp:
    fig.savefig(tmp)
  plt.close(fig)
  return path
