"""Inference API for a robot loop: `Detector.load(path)` then `detector(points) -> boxes`.

`path` is either an exported artifact directory (`deploy/export.py`: model.jaxexport +
metadata.json) or a training workdir: then `<workdir>/export` is used when it holds an artifact,
otherwise the latest checkpoint of `<workdir>/checkpoints` is exported there first (this one path
imports the model and checkpoint code; running an artifact needs only jax, numpy and
`mambakd_jax.data.voxelize`). The workdir of a whole `--mode run` (teacher/, student/,
student_kd/) stands for the model it was run to make: its distilled student, `<workdir>/student_kd`.

Per call (batch 1): the host crops the cloud to the point-cloud range, subsamples it to the
artifact's `max_points` (seeded, uniform) if needed, voxelizes it, pads it, and runs the compiled
function, which was warmed up at load time.
"""

from __future__ import annotations

import json
import os
import time
from typing import Any, Dict, Optional, Sequence

import jax
import numpy as np

from mambakd_jax.data.voxelize import voxelize
from mambakd_jax.deploy import export as dexport

RUN_PRODUCT = "student_kd"   # what a `--mode run` workdir is loaded as: its distilled student


class Detector:
  """A warm, compiled detector for one point cloud at a time.

  Attributes:
    class_names, point_cloud_range, voxel_size, max_points, max_voxels, num_point_features:
      from the artifact metadata. operating_points: {class: best-F1 score threshold, precision, recall}
      on the validation split when the exported checkpoint was evaluated ({} otherwise).
    last_timing: {"preprocess_ms", "infer_ms", "total_ms"} of the latest call.
  """

  def __init__(self, exported: Any, metadata: Dict[str, Any], warmup: bool = True, seed: int = 0):
    self.metadata = dict(metadata)
    self.class_names = list(metadata["class_names"])
    self.point_cloud_range = [float(v) for v in metadata["point_cloud_range"]]
    self.voxel_size = [float(v) for v in metadata["voxel_size"]]
    self.max_points = int(metadata["max_points"])
    self.max_voxels = int(metadata["max_voxels"])
    self.num_point_features = int(metadata["num_point_features"])
    self.operating_points = dict(metadata.get("operating_points") or {})
    self.seed = int(seed)
    self._exported = exported
    self._fn = jax.jit(exported.call)
    self.last_timing: Dict[str, float] = {}
    if warmup:
      self(np.zeros((1, self.num_point_features), np.float32))

  # ------------------------------------------------------------------ loading
  @classmethod
  def load(cls, path: str, *, config: Any = None, export_dir: Optional[str] = None,
           platforms: Optional[Sequence[str]] = None, warmup: bool = True) -> "Detector":
    """Loads an artifact dir, or a workdir (exporting its latest checkpoint when needed).

    Args:
      path: artifact directory or training workdir.
      config: the workdir's config (ConfigDict or a path to its JSON); default
        `<workdir>/config.json`. Unused for an artifact.
      export_dir: where a workdir's export goes (default `<workdir>/export`).
      platforms: export platforms (default: the current backend).
    """
    path = os.fspath(path)
    if not os.path.isdir(path):
      raise ValueError(f"Detector.load: {path} is not a directory")
    if dexport.is_artifact(path):
      return cls(*dexport.load_artifact(path), warmup=warmup)
    ckpt_dir = os.path.join(path, "checkpoints")
    if not os.path.isdir(ckpt_dir) and not dexport.is_artifact(os.path.join(path, "export")):
      kd = os.path.join(path, RUN_PRODUCT)
      if os.path.isdir(os.path.join(kd, "checkpoints")) or dexport.is_artifact(os.path.join(kd, "export")):
        return cls.load(kd, config=config, export_dir=export_dir, platforms=platforms, warmup=warmup)
    out = export_dir or os.path.join(path, "export")
    if dexport.is_artifact(out) and not _newer_checkpoint(ckpt_dir, out):
      return cls(*dexport.load_artifact(out), warmup=warmup)
    if not os.path.isdir(ckpt_dir):
      raise ValueError(f"Detector.load: {path} is neither an exported artifact "
                       f"({dexport.MODEL_FILE} + {dexport.METADATA_FILE}) nor a workdir with checkpoints/ "
                       f"(or a run workdir with {RUN_PRODUCT}/checkpoints/)")
    export_workdir(path, config=config, out_dir=out, platforms=platforms)
    return cls(*dexport.load_artifact(out), warmup=warmup)

  def score_threshold(self, classes: Optional[Sequence[str]] = None, default: float = 0.3) -> float:
    """The score threshold for detecting `classes` (default: all): the lowest of their best-F1
    thresholds on the validation split (metadata "operating_points", written at export when the
    exported checkpoint had been evaluated), else `default`. Class names match case-insensitively."""
    ops = {c.lower(): o for c, o in self.operating_points.items()}
    want = [c.lower() for c in (classes if classes is not None else self.class_names)]
    found = [float(ops[c]["score"]) for c in want if c in ops]
    return min(found) if found else float(default)

  # ------------------------------------------------------------------ inference
  def preprocess(self, points: np.ndarray, intensity_scale: float = 1.0) -> Dict[str, np.ndarray]:
    """(N, F_in) cloud -> the 5 padded input arrays (+ "num_points"); see `prepare_inputs`."""
    return prepare_inputs(points, self.point_cloud_range, self.voxel_size, self.max_points,
                          self.max_voxels, self.num_point_features, self.seed, intensity_scale)

  def __call__(self, points: np.ndarray, score_thresh: float = 0.0,
               intensity_scale: float = 1.0) -> Dict[str, Any]:
    """Detects objects in one cloud.

    Returns a dict of numpy arrays over the n kept detections (valid, score >= score_thresh,
    descending score): boxes (n, 9) (x, y, z_centre, dx, dy, dz, yaw, vx, vy), scores (n,),
    labels (n,) int, names (list of n class names), num_points (points fed to the model).
    """
    t0 = time.perf_counter()
    inp = self.preprocess(points, intensity_scale)
    t1 = time.perf_counter()
    out = self._fn(*(inp[k] for k in dexport.INPUT_NAMES))
    out = jax.device_get(jax.block_until_ready(out))
    t2 = time.perf_counter()
    keep = np.asarray(out["mask"], bool) & (np.asarray(out["scores"]) >= score_thresh)
    order = np.argsort(-np.asarray(out["scores"])[keep], kind="stable")
    boxes = np.asarray(out["boxes"])[keep][order]
    scores = np.asarray(out["scores"])[keep][order]
    labels = np.asarray(out["labels"])[keep][order].astype(np.int64)
    names = [self.class_names[int(i)] if 0 <= int(i) < len(self.class_names) else "unknown" for i in labels]
    self.last_timing = {"preprocess_ms": 1e3 * (t1 - t0), "infer_ms": 1e3 * (t2 - t1),
                        "total_ms": 1e3 * (time.perf_counter() - t0)}
    return {"boxes": boxes, "scores": scores, "labels": labels, "names": names,
            "num_points": int(inp["num_points"])}

  def raw(self, inputs: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
    """Runs the compiled function on already-prepared inputs (the 5 arrays of `preprocess`)."""
    return jax.device_get(self._fn(*(inputs[k] for k in dexport.INPUT_NAMES)))


def prepare_inputs(points: np.ndarray, point_cloud_range: Sequence[float], voxel_size: Sequence[float],
                   max_points: int, max_voxels: int, num_features: int, seed: int = 0,
                   intensity_scale: float = 1.0) -> Dict[str, np.ndarray]:
  """Host preprocessing of one (N, F_in) cloud into the exported function's 5 padded inputs.

  Columns used: x, y, z and (if present) the 4th column (intensity) times `intensity_scale`; the
  remaining model features (nuScenes time lag) are 0, as for a single sweep, so raw nuScenes
  files' 5th column (ring index) is ignored. Points outside the half-open range or non-finite are
  dropped; above `max_points` a seeded uniform subsample is kept. Returns points (P, F),
  point_mask (P,), point_voxel (P,), voxel_coords (V, 3), voxel_mask (V,), num_points ().
  """
  pts = np.asarray(points)
  if pts.ndim != 2 or pts.shape[1] < 3:
    raise ValueError(f"points must be (N, >=3), got shape {pts.shape}")
  if not np.issubdtype(pts.dtype, np.floating):
    raise ValueError(f"points must be floating point, got {pts.dtype}")
  f = int(num_features)
  feats = np.zeros((pts.shape[0], f), np.float32)
  ncopy = min(pts.shape[1], 4, f)
  feats[:, :ncopy] = pts[:, :ncopy]
  if ncopy >= 4:
    feats[:, 3] *= intensity_scale
  r = np.asarray(point_cloud_range, np.float32)
  with np.errstate(invalid="ignore"):
    keep = np.all(np.isfinite(feats), axis=1) & np.all((feats[:, :3] >= r[:3]) & (feats[:, :3] < r[3:]), axis=1)
  feats = feats[keep]
  if feats.shape[0] > max_points:
    rng = np.random.default_rng(seed)
    feats = feats[np.sort(rng.choice(feats.shape[0], max_points, replace=False))]
  n = feats.shape[0]
  vox = voxelize(feats, point_cloud_range, voxel_size, max_voxels)
  pad = np.zeros((max_points, f), np.float32)
  pad[:n] = feats
  pv = np.full((max_points,), -1, np.int32)
  pv[:n] = vox.point_voxel
  pmask = pv >= 0
  pad[~pmask] = 0.0
  return {"points": pad, "point_mask": pmask, "point_voxel": pv,
          "voxel_coords": vox.coords.astype(np.int32), "voxel_mask": vox.mask.astype(bool),
          "num_points": np.asarray(int(pmask.sum()))}


def _newer_checkpoint(ckpt_dir: str, artifact_dir: str) -> bool:
  """True when a checkpoint step newer than the one the artifact was exported from exists."""
  if not os.path.isdir(ckpt_dir):
    return False
  steps = [int(d) for d in os.listdir(ckpt_dir) if d.isdigit()]
  if not steps:
    return False
  with open(os.path.join(artifact_dir, dexport.METADATA_FILE)) as f:
    md = json.load(f)
  return max(steps) > int(md.get("checkpoint_step", -1))


def _load_config(workdir: str, config: Any) -> Any:
  import ml_collections
  if config is None:
    config = os.path.join(workdir, "config.json")
  if isinstance(config, (str, os.PathLike)):
    if not os.path.isfile(config):
      raise ValueError(f"no config for {workdir}: {config} not found; pass config=ConfigDict or a JSON path")
    with open(config) as f:
      return ml_collections.ConfigDict(json.load(f))
  return config


def export_workdir(workdir: str, *, config: Any = None, out_dir: Optional[str] = None,
                   platforms: Optional[Sequence[str]] = None) -> str:
  """Exports the latest checkpoint of `<workdir>/checkpoints` (a detector or a distilled student:
  then `params["detector"]` is taken) to `out_dir` (default `<workdir>/export`)."""
  from mambakd_jax.train.checkpoint import restore_variables   # training code: only on this path
  cfg = _load_config(workdir, config)
  step, variables = restore_variables(workdir)
  return dexport.export_detector(cfg, variables, out_dir or os.path.join(workdir, "export"), platforms,
                                 checkpoint_step=int(step), source=os.path.abspath(workdir),
                                 **dexport.operating_points_of(workdir, int(step)))
