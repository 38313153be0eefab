"""Export a trained detector as a self-contained `jax.export` artifact (params baked in).

Artifact directory layout:
  model.jaxexport   the serialized `jax.export.Exported` (StableHLO + the params as constants)
  metadata.json     class names, point-cloud range, voxel size, max points / voxels, input and
                    output signature, platforms, jax version, provenance

The exported function works on ONE sample (batch 1) with static sizes P = max_points and
V = max_voxels:
  predict(points (P, F) f32, point_mask (P,) bool, point_voxel (P,) i32,
          voxel_coords (V, 3) i32 (z, y, x), voxel_mask (V,) bool)
    -> {"boxes": (K, 9) f32, "scores": (K,) f32, "labels": (K,) i32, "mask": (K,) bool}
Voxelization happens on the host (`mambakd_jax.data.voxelize`), see `deploy/detector.py`.
Loading an artifact needs only jax + numpy (`load_artifact`), never the model or training code.
"""

from __future__ import annotations

import datetime
import json
import os
from typing import Any, Callable, Dict, Mapping, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import export as jax_export

from mambakd_jax import fileio

MODEL_FILE = "model.jaxexport"
METADATA_FILE = "metadata.json"
INPUT_NAMES = ("points", "point_mask", "point_voxel", "voxel_coords", "voxel_mask")
OUTPUT_NAMES = ("boxes", "scores", "labels", "mask")
FORMAT_VERSION = 1


def input_specs(max_points: int, max_voxels: int, num_features: int) -> Tuple[jax.ShapeDtypeStruct, ...]:
  """Static input signature of the exported predict function."""
  return (jax.ShapeDtypeStruct((max_points, num_features), jnp.float32),
          jax.ShapeDtypeStruct((max_points,), jnp.bool_),
          jax.ShapeDtypeStruct((max_points,), jnp.int32),
          jax.ShapeDtypeStruct((max_voxels, 3), jnp.int32),
          jax.ShapeDtypeStruct((max_voxels,), jnp.bool_))


def make_batch(points, point_mask, point_voxel, voxel_coords, voxel_mask, max_boxes: int = 1) -> Dict[str, Any]:
  """One-sample arrays -> the (B=1) batch dict of `data/batch.py` with empty GT (all masked)."""
  return {
      "points": points[None], "point_mask": point_mask[None], "point_voxel": point_voxel[None],
      "voxel_coords": voxel_coords[None], "voxel_mask": voxel_mask[None],
      "gt_boxes": jnp.zeros((1, max_boxes, 9), jnp.float32),
      "gt_labels": jnp.full((1, max_boxes), -1, jnp.int32),
      "gt_mask": jnp.zeros((1, max_boxes), jnp.bool_),
  }


def detector_predict_fn(config: Any, variables: Mapping[str, Any]) -> Callable:
  """predict(...) of the configured detector: eval-mode forward + head decode, variables closed over."""
  from mambakd_jax.models import detector as det   # model code: only needed to *create* an artifact
  model = det.Detector(config)
  max_boxes = int(config.data.max_boxes)

  def predict(points, point_mask, point_voxel, voxel_coords, voxel_mask):
    batch = make_batch(points, point_mask, point_voxel, voxel_coords, voxel_mask, max_boxes)
    out = model.apply(variables, batch, train=False)
    d = det.detector_decode(config, out)
    return {"boxes": d.boxes[0].astype(jnp.float32), "scores": d.scores[0].astype(jnp.float32),
            "labels": d.labels[0].astype(jnp.int32), "mask": d.mask[0]}

  return predict


def metadata_from_config(config: Any, **extra: Any) -> Dict[str, Any]:
  """The metadata an artifact needs for host-side preprocessing and for reading its outputs."""
  d = config.data
  md = {
      "class_names": [str(c) for c in d.class_names],
      "point_cloud_range": [float(v) for v in d.point_cloud_range],
      "voxel_size": [float(v) for v in d.voxel_size],
      "max_points": int(d.max_points),
      "max_voxels": int(d.max_voxels),
      "num_point_features": int(d.num_point_features),
      "config_name": str(config.get("name", "")),
      "scale": str(config.get("scale", "")),
  }
  md.update(extra)
  return md


def _check_metadata(md: Mapping[str, Any]) -> None:
  for k in ("class_names", "point_cloud_range", "voxel_size", "max_points", "max_voxels",
            "num_point_features"):
    if k not in md:
      raise ValueError(f"artifact metadata is missing {k!r}")
  if len(md["point_cloud_range"]) != 6 or len(md["voxel_size"]) != 3:
    raise ValueError("metadata point_cloud_range needs 6 values and voxel_size 3")
  for k in ("max_points", "max_voxels", "num_point_features"):
    if int(md[k]) < 1:
      raise ValueError(f"metadata {k} must be >= 1, got {md[k]}")


def export_predict_fn(predict_fn: Callable, metadata: Mapping[str, Any], out_dir: str,
                      platforms: Optional[Sequence[str]] = None) -> str:
  """Exports `predict_fn` (signature in the module docstring) to `out_dir`; returns out_dir.

  Args:
    predict_fn: a jax-traceable function of the 5 inputs returning the 4-key output dict.
    metadata: at least class_names, point_cloud_range, voxel_size, max_points, max_voxels,
      num_point_features.
    platforms: e.g. ("cpu", "cuda"); default: the current backend.
  """
  md = dict(metadata)
  _check_metadata(md)
  specs = input_specs(int(md["max_points"]), int(md["max_voxels"]), int(md["num_point_features"]))
  kwargs = {"platforms": tuple(platforms)} if platforms else {}
  exp = jax_export.export(jax.jit(predict_fn), **kwargs)(*specs)
  outs = jax.eval_shape(predict_fn, *specs)
  if not isinstance(outs, dict) or set(outs) != set(OUTPUT_NAMES):
    raise ValueError(f"predict_fn must return a dict with keys {OUTPUT_NAMES}, got "
                     f"{sorted(outs) if isinstance(outs, dict) else type(outs).__name__}")
  blob = exp.serialize()
  os.makedirs(out_dir, exist_ok=True)
  tmp = os.path.join(out_dir, MODEL_FILE + ".tmp")
  with open(tmp, "wb") as f:
    f.write(bytes(blob))
  os.replace(tmp, os.path.join(out_dir, MODEL_FILE))
  md.update({
      "format_version": FORMAT_VERSION,
      "inputs": {n: {"shape": list(s.shape), "dtype": str(np.dtype(s.dtype))} for n, s in zip(INPUT_NAMES, specs)},
      "outputs": {n: {"shape": list(outs[n].shape), "dtype": str(np.dtype(outs[n].dtype))} for n in OUTPUT_NAMES},
      "max_detections": int(outs["boxes"].shape[0]),
      "platforms": list(exp.platforms),
      "jax_version": jax.__version__,
      "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
      "model_bytes": len(blob),
  })
  fileio.write_json(os.path.join(out_dir, METADATA_FILE), md, indent=2, sort_keys=True)
  return out_dir


def portable_config(config: Any) -> Any:
  """`config` with scan_method "fused" where "auto" / "native" would pick the native CPU kernel."""
  from mambakd_jax.ops import scan
  model = config.get("model") if hasattr(config, "get") else None
  b3d = model.get("backbone3d") if model is not None and hasattr(model, "get") else None
  if b3d is None:
    return config
  method = str(b3d.get("scan_method", "auto"))
  if method == "native" or (method == "auto" and scan.default_method() == "native"):
    config = config.copy_and_resolve_references()
    with config.unlocked():
      config.model.backbone3d.scan_method = "fused"
  return config


def export_detector(config: Any, variables: Mapping[str, Any], out_dir: str,
                    platforms: Optional[Sequence[str]] = None, **extra_metadata: Any) -> str:
  """Exports the configured detector with `variables` ({"params", "batch_stats"?}) baked in.

  The artifact holds only portable StableHLO: where the selective scan would run the native CPU
  kernel (a custom call that an artifact cannot carry), it is exported with the pure-JAX "fused"
  scan (the same math)."""
  variables = jax.tree.map(jnp.asarray, dict(variables))
  config = portable_config(config)
  return export_predict_fn(detector_predict_fn(config, variables),
                           metadata_from_config(config, **extra_metadata), out_dir, platforms)


def operating_points_of(workdir: str, step: int) -> Dict[str, Any]:
  """Extra metadata from `<workdir>/eval.json` when it evaluated checkpoint `step`: {"operating_points":
  {class: {"score", "precision", "recall", "f1"}}} (each class's best-F1 score threshold on the validation
  split, `pipeline.evaluate`), else {} (no evaluation of that step: the artifact carries no thresholds)."""
  path = os.path.join(workdir, "eval.json")
  try:
    with open(path) as f:
      ev = json.load(f)
  except (OSError, ValueError):
    return {}
  key = str(ev.get("key", ""))
  ops = (ev.get("metrics") or {}).get("operating_points")
  if not ops or key.rsplit("@", 1)[-1] != str(int(step)):
    return {}
  return {"operating_points": {str(c): {k: float(v) for k, v in o.items()} for c, o in ops.items()}}


def is_artifact(path: str) -> bool:
  return os.path.isfile(os.path.join(path, MODEL_FILE)) and os.path.isfile(os.path.join(path, METADATA_FILE))


def load_artifact(path: str) -> Tuple[Any, Dict[str, Any]]:
  """(jax.export.Exported, metadata dict) of an artifact directory. Needs only jax."""
  if not is_artifact(path):
    raise ValueError(f"{path} is not an exported detector (needs {MODEL_FILE} and {METADATA_FILE})")
  with open(os.path.join(path, METADATA_FILE)) as f:
    md = json.load(f)
  _check_metadata(md)
  if int(md.get("format_version", FORMAT_VERSION)) > FORMAT_VERSION:
    raise ValueError(f"{path}: artifact format {md['format_version']} is newer than this code ({FORMAT_VERSION})")
  with open(os.path.join(path, MODEL_FILE), "rb") as f:
    exp = jax_export.deserialize(bytearray(f.read()))
  return exp, md
