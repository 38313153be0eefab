"""Model detections (LiDAR frame) -> the official nuScenes submission JSON, validated.

Box convention in: (x, y, z_centre, dx, dy, dz, yaw, vx, vy) in the LiDAR frame, yaw from +x
towards +y (docs/architecture.md). Out, per box (global frame):
  translation = ego2global @ lidar2ego @ [x, y, z, 1]
  rotation    = quaternion of R(ego2global) R(lidar2ego) Rz(yaw), (w, x, y, z)
  size        = [w, l, h] = [dy, dx, dz] (devkit Box: length lies along the heading)
  velocity    = xy of R(ego2global) R(lidar2ego) [vx, vy, 0]
  attribute   = the OpenPCDet / mmdet3d speed heuristic (`attribute_for`).
"""

from __future__ import annotations

import math
import os
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from mambakd_jax.eval import nuscenes_metrics as nm

DEFAULT_ATTRIBUTE = {
    "car": "vehicle.parked", "truck": "vehicle.parked", "trailer": "vehicle.parked",
    "construction_vehicle": "vehicle.parked", "bus": "vehicle.moving",
    "pedestrian": "pedestrian.moving", "bicycle": "cycle.without_rider",
    "motorcycle": "cycle.without_rider", "barrier": "", "traffic_cone": "",
}
MOVING_SPEED = 0.2  # m/s
DEFAULT_META = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
                "use_external": False}

Transforms = Union[Callable[[str], Tuple[np.ndarray, np.ndarray]],
                   Mapping[str, Tuple[np.ndarray, np.ndarray]]]


def attribute_for(name: str, speed: float) -> str:
  """Attribute from class and speed: moving vehicles / ridden cycles above 0.2 m/s, else
  standing pedestrians and stopped buses, else the class default."""
  if speed > MOVING_SPEED:
    if name in ("car", "construction_vehicle", "bus", "truck", "trailer"):
      return "vehicle.moving"
    if name in ("bicycle", "motorcycle"):
      return "cycle.with_rider"
  else:
    if name == "pedestrian":
      return "pedestrian.standing"
    if name == "bus":
      return "vehicle.stopped"
  return DEFAULT_ATTRIBUTE[name]


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
  """(N, 3, 3) rotation matrices -> (N, 4) unit quaternions (w, x, y, z) with w >= 0."""
  r = np.asarray(r, np.float64)
  tr = np.trace(r, axis1=-2, axis2=-1)
  cand = np.stack([
      np.stack([1 + tr, r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                r[..., 1, 0] - r[..., 0, 1]], -1),
      np.stack([r[..., 2, 1] - r[..., 1, 2], 1 + r[..., 0, 0] - r[..., 1, 1] - r[..., 2, 2],
                r[..., 0, 1] + r[..., 1, 0], r[..., 0, 2] + r[..., 2, 0]], -1),
      np.stack([r[..., 0, 2] - r[..., 2, 0], r[..., 0, 1] + r[..., 1, 0],
                1 - r[..., 0, 0] + r[..., 1, 1] - r[..., 2, 2], r[..., 1, 2] + r[..., 2, 1]], -1),
      np.stack([r[..., 1, 0] - r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0],
                r[..., 1, 2] + r[..., 2, 1], 1 - r[..., 0, 0] - r[..., 1, 1] + r[..., 2, 2]], -1),
  ], -2)  # (N, 4, 4): row k is 4 q_k q (numerically best for the largest |q_k|)
  diag = np.stack([1 + tr, 1 + r[..., 0, 0] - r[..., 1, 1] - r[..., 2, 2],
                   1 - r[..., 0, 0] + r[..., 1, 1] - r[..., 2, 2],
                   1 - r[..., 0, 0] - r[..., 1, 1] + r[..., 2, 2]], -1)
  k = np.argmax(diag, axis=-1)
  q = np.take_along_axis(cand, k[..., None, None], axis=-2)[..., 0, :]
  q = q / np.linalg.norm(q, axis=-1, keepdims=True)
  return np.where(q[..., :1] < 0, -q, q)


def _check_transform(m: Any, what: str) -> np.ndarray:
  m = np.asarray(m, np.float64)
  if m.shape != (4, 4) or not np.isfinite(m).all():
    raise ValueError(f"{what} must be a finite 4x4 matrix, got shape {m.shape}")
  r = m[:3, :3]
  if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
    raise ValueError(f"{what} rotation block is not a proper rotation")
  return m


def lidar_boxes_to_global(boxes: np.ndarray, lidar2ego: np.ndarray,
                          ego2global: np.ndarray) -> Dict[str, np.ndarray]:
  """(N, 9) or (N, 7) LiDAR boxes -> translation (N, 3), size wlh (N, 3), rotation (N, 4),
  velocity (N, 2) in the global frame (velocity 0 for 7-column boxes)."""
  boxes = np.asarray(boxes, np.float64)
  if boxes.ndim != 2 or boxes.shape[1] not in (7, 9):
    raise ValueError(f"boxes must be (N, 7) or (N, 9), got {boxes.shape}")
  l2e = _check_transform(lidar2ego, "lidar2ego")
  e2g = _check_transform(ego2global, "ego2global")
  m = e2g @ l2e
  n = len(boxes)
  centre = np.c_[boxes[:, :3], np.ones(n)] @ m.T
  yaw = boxes[:, 6]
  rz = np.zeros((n, 3, 3))
  rz[:, 0, 0], rz[:, 0, 1] = np.cos(yaw), -np.sin(yaw)
  rz[:, 1, 0], rz[:, 1, 1] = np.sin(yaw), np.cos(yaw)
  rz[:, 2, 2] = 1.0
  rot = matrix_to_quaternion(m[:3, :3][None] @ rz)
  vel_l = np.zeros((n, 3))
  if boxes.shape[1] == 9:
    vel_l[:, :2] = boxes[:, 7:9]
  vel = vel_l @ m[:3, :3].T
  return {"translation": centre[:, :3], "size": boxes[:, [4, 3, 5]], "rotation": rot,
          "velocity": vel[:, :2]}


def _get_transforms(transforms: Transforms, token: str) -> Tuple[np.ndarray, np.ndarray]:
  try:
    pair = transforms(token) if callable(transforms) else transforms[token]
  except KeyError as e:
    raise ValueError(f"no lidar2ego / ego2global transforms for sample {token}") from e
  if len(pair) != 2:
    raise ValueError(f"transforms for sample {token} must be (lidar2ego, ego2global)")
  return pair[0], pair[1]


def sample_boxes_to_records(token: str, boxes: np.ndarray, scores: np.ndarray,
                            labels: np.ndarray, class_names: Sequence[str],
                            transforms: Transforms, max_boxes: int = 500) -> List[Dict[str, Any]]:
  """One sample's detections -> up to `max_boxes` submission records (highest scores first)."""
  boxes = np.asarray(boxes, np.float64)
  if boxes.size == 0:
    boxes = boxes.reshape(0, 9)
  if boxes.ndim != 2:
    raise ValueError(f"sample {token}: boxes must be (K, 9) or (K, 7), got {boxes.shape}")
  scores = np.asarray(scores, np.float64).reshape(-1)
  labels = np.asarray(labels, np.int64).reshape(-1)
  if not (len(boxes) == len(scores) == len(labels)):
    raise ValueError(f"sample {token}: boxes {boxes.shape}, scores {scores.shape} and labels "
                     f"{labels.shape} disagree in length")
  if len(labels) and (labels.min() < 0 or labels.max() >= len(class_names)):
    raise ValueError(f"sample {token}: labels must be in [0, {len(class_names)})")
  if not np.isfinite(scores).all() or not np.isfinite(boxes).all():
    raise ValueError(f"sample {token}: boxes and scores must be finite")
  order = np.argsort(-scores, kind="stable")[:max_boxes]
  boxes, scores, labels = boxes[order], scores[order], labels[order]
  if len(boxes) == 0:
    return []
  l2e, e2g = _get_transforms(transforms, token)
  g = lidar_boxes_to_global(boxes, l2e, e2g)
  speed = np.linalg.norm(g["velocity"], axis=-1)
  recs = []
  for i in range(len(boxes)):
    name = class_names[labels[i]]
    recs.append({
        "sample_token": token,
        "translation": [float(v) for v in g["translation"][i]],
        "size": [float(v) for v in g["size"][i]],
        "rotation": [float(v) for v in g["rotation"][i]],
        "velocity": [float(v) for v in g["velocity"][i]],
        "detection_name": name,
        "detection_score": float(scores[i]),
        "attribute_name": attribute_for(name, float(speed[i])),
    })
  return recs


def detections_to_submission(detections: Mapping[str, Mapping[str, np.ndarray]],
                             class_names: Sequence[str], transforms: Transforms,
                             sample_tokens: Optional[Sequence[str]] = None,
                             max_boxes: int = 500, meta: Optional[Mapping[str, Any]] = None
                             ) -> Dict[str, Any]:
  """Builds and validates a submission.

  detections: sample_token -> {"boxes": (K, 9), "scores": (K,), "labels": (K,), optional
  "mask": (K,) bool}; labels index `class_names` (each must be a nuScenes detection name).
  transforms: sample_token -> (lidar2ego 4x4, ego2global 4x4), a mapping or a callable.
  sample_tokens: every sample the submission must contain (missing ones raise; default: the keys).
  """
  bad = [c for c in class_names if c not in nm.DETECTION_NAMES]
  if bad:
    raise ValueError(f"class names {bad} are not nuScenes detection names {nm.DETECTION_NAMES}")
  tokens = list(sample_tokens) if sample_tokens is not None else list(detections)
  missing = [t for t in tokens if t not in detections]
  if missing:
    raise ValueError(f"{len(missing)} samples have no detections entry, e.g. {missing[0]}")
  results = {}
  for t in tokens:
    d = detections[t]
    boxes, scores, labels = np.asarray(d["boxes"]), np.asarray(d["scores"]), np.asarray(d["labels"])
    if "mask" in d:
      m = np.asarray(d["mask"], bool)
      boxes, scores, labels = boxes[m], scores[m], labels[m]
    results[t] = sample_boxes_to_records(t, boxes, scores, labels, class_names, transforms,
                                         max_boxes)
  sub = {"meta": dict(meta or DEFAULT_META), "results": results}
  validate_submission(sub, tokens, max_boxes=max_boxes)
  return sub


def from_batch(sample_tokens: Sequence[str], boxes: np.ndarray, scores: np.ndarray,
               labels: np.ndarray, mask: np.ndarray) -> Dict[str, Dict[str, np.ndarray]]:
  """Padded head output (B, K, 9) boxes, (B, K) scores / labels / mask -> `detections` dict."""
  boxes, scores = np.asarray(boxes), np.asarray(scores)
  labels, mask = np.asarray(labels), np.asarray(mask, bool)
  if boxes.ndim != 3 or boxes.shape[:2] != scores.shape or scores.shape != labels.shape or \
      labels.shape != mask.shape or len(sample_tokens) != boxes.shape[0]:
    raise ValueError(f"from_batch: tokens {len(sample_tokens)}, boxes {boxes.shape}, scores "
                     f"{scores.shape}, labels {labels.shape}, mask {mask.shape} disagree")
  return {t: {"boxes": boxes[i][mask[i]], "scores": scores[i][mask[i]],
              "labels": labels[i][mask[i]]} for i, t in enumerate(sample_tokens)}


def _is_num_list(v: Any, n: int) -> bool:
  return (isinstance(v, (list, tuple)) and len(v) == n and
          all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
              for x in v))


def validate_submission(sub: Mapping[str, Any], sample_tokens: Optional[Iterable[str]] = None,
                        exact: bool = True, max_boxes: int = 500) -> None:
  """Checks a submission dict; raises ValueError naming the first problem.

  With sample_tokens, the result samples must equal them (exact) or contain them (not exact).
  """
  if not isinstance(sub, Mapping) or "results" not in sub or "meta" not in sub:
    raise ValueError("submission needs the keys 'meta' and 'results'")
  meta, res = sub["meta"], sub["results"]
  if not isinstance(meta, Mapping):
    raise ValueError("submission['meta'] must be a dict")
  for k in DEFAULT_META:
    if k in meta and not isinstance(meta[k], bool):
      raise ValueError(f"meta[{k!r}] must be a bool")
  if not isinstance(res, Mapping):
    raise ValueError("submission['results'] must be a dict sample_token -> list")
  if sample_tokens is not None:
    want = set(sample_tokens)
    missing = want - set(res)
    if missing:
      raise ValueError(f"{len(missing)} samples are missing from the results, "
                       f"e.g. {sorted(missing)[0]}")
    extra = set(res) - want
    if exact and extra:
      raise ValueError(f"{len(extra)} result samples are not in the split, e.g. {sorted(extra)[0]}")
  attrs = set(nm.ATTRIBUTE_NAMES) | {""}
  for token, boxes in res.items():
    if not isinstance(boxes, list):
      raise ValueError(f"results[{token!r}] must be a list")
    if len(boxes) > max_boxes:
      raise ValueError(f"results[{token!r}] has {len(boxes)} boxes; at most {max_boxes}")
    for b in boxes:
      if not isinstance(b, Mapping):
        raise ValueError(f"results[{token!r}] holds a non-dict box")
      if b.get("sample_token") != token:
        raise ValueError(f"box under {token!r} has sample_token {b.get('sample_token')!r}")
      for key, n in (("translation", 3), ("size", 3), ("rotation", 4), ("velocity", 2)):
        if not _is_num_list(b.get(key), n):
          raise ValueError(f"box of sample {token}: {key!r} must be {n} finite numbers, got "
                           f"{b.get(key)!r}")
      if min(b["size"]) <= 0:
        raise ValueError(f"box of sample {token}: sizes must be > 0, got {b['size']}")
      if abs(np.linalg.norm(b["rotation"]) - 1.0) > 1e-3:
        raise ValueError(f"box of sample {token}: rotation {b['rotation']} is not a unit "
                         "quaternion")
      if b.get("detection_name") not in nm.DETECTION_NAMES:
        raise ValueError(f"box of sample {token}: unknown detection_name "
                         f"{b.get('detection_name')!r}")
      s = b.get("detection_score")
      if not isinstance(s, float) or not math.isfinite(s):
        raise ValueError(f"box of sample {token}: detection_score must be a finite float, "
                         f"got {s!r}")
      if "attribute_name" not in b or b["attribute_name"] not in attrs:
        raise ValueError(f"box of sample {token}: attribute_name must be one of {sorted(attrs)}, "
                         f"got {b.get('attribute_name')!r}")


def write_submission(sub: Mapping[str, Any], path: str) -> str:
  """Writes the submission JSON (validated first); returns the path."""
  from mambakd_jax import fileio
  validate_submission(sub)
  return fileio.write_json(path, sub)


def transform_matrix(translation: Sequence[float], rotation: Sequence[float]) -> np.ndarray:
  """4x4 from a translation and a (w, x, y, z) quaternion."""
  m = np.eye(4)
  m[:3, :3] = nm.quaternion_to_matrix(np.asarray(rotation, np.float64)[None])[0]
  m[:3, 3] = translation
  return m


def transforms_from_dataroot(dataroot: str, version: str
                             ) -> Dict[str, Tuple[np.ndarray, np.ndarray]]:
  """sample_token -> (lidar2ego, ego2global) of its LIDAR_TOP key frame, from the JSON tables."""
  root = os.path.join(dataroot, version)
  load = lambda n: nm._load_table(root, n)  # pylint: disable=protected-access
  channel = {r["token"]: r["channel"] for r in load("sensor")}
  cs = {r["token"]: r for r in load("calibrated_sensor")}
  poses = {r["token"]: r for r in load("ego_pose")}
  out = {}
  for sd in load("sample_data"):
    c = cs[sd["calibrated_sensor_token"]]
    if sd["is_key_frame"] and channel[c["sensor_token"]] == "LIDAR_TOP":
      p = poses[sd["ego_pose_token"]]
      out[sd["sample_token"]] = (transform_matrix(c["translation"], c["rotation"]),
                                 transform_matrix(p["translation"], p["rotation"]))
  return out
