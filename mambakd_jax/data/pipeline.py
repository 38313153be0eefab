"""The input pipeline: info records -> augmented samples -> static-shape batches (ops/batch_spec.py).

    ds = make_dataset(config, "train", train=True, workdir=wd)
    sampler = StepSampler(ds, batch_size=2, seed=config.train.seed)   # train/loop.py: the training order
    epoch, batch = sampler.batch(step)
    for batch, tokens in make_dataset(config, "val", train=False, workdir=wd).eval_iterator(2): ...

One seed rule. The training order is StepSampler's: epoch e is `default_rng([train.seed, e])
.permutation(n)` and step s takes its slice. Sample i of epoch e is augmented with
`default_rng([data.seed, e, i])` (GT sampling, global augmentation, point shuffle, subsampling), so
for a given config and dataroot a batch depends only on the step, never on worker count, timing or
which process loads which rows. Evaluation (`eval_iterator`) goes in order, unaugmented, its
subsampling seeded with `default_rng([data.seed, 104729, i])`; `config.data.subset` picks its
training subset with `default_rng([data.seed, 31337])`, and `config.data.labelled_fraction` the frames of
that subset whose labels are kept by the same rule (so `subset=f` trains on exactly the labelled frames
of `labelled_fraction=f`); an unlabelled frame has no boxes, no GT sampling and is not in the GT
database, and its batch row says `labelled=False`. Points are cropped to the half-open
point-cloud range; clouds over P = max_points are subsampled without replacement; boxes are kept
when their centre lies inside the xy range and beyond M = max_boxes the first M are kept.
Prepared infos and the GT database are cached in `<workdir>/cache`.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import hashlib
import json
import os
import threading
import warnings
from typing import Any, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np

from mambakd_jax import fileio
from mambakd_jax.config import knob
from mambakd_jax.data import augment as aug
from mambakd_jax.data import buckets
from mambakd_jax.data import custom as custom_fmt
from mambakd_jax.data import gt_database as gtdb
from mambakd_jax.data import nuscenes as nu
from mambakd_jax.data import synthetic
from mambakd_jax.data.voxelize import voxelize
from mambakd_jax.ops.batch_spec import BATCH_KEYS, OPTIONAL_KEYS

_EVAL_SALT = 104729


def _synthetic_meta(s) -> Dict[str, Any]:
  return {"seed": int(s.seed), "scenes": int(s.scenes), "samples_per_scene": int(s.samples_per_scene),
          "sweeps": int(s.sweeps), "beams": int(s.beams), "azimuth_steps": int(s.azimuth_steps),
          "range_m": float(s.range_m), "objects_per_scene": int(knob(s, "objects_per_scene", 24))}


LOCK_TIMEOUT_ENV = fileio.LOCK_TIMEOUT_ENV   # seconds to wait for another host's generation


def _synthetic_ready(root: str, want: Dict[str, Any]) -> Tuple[bool, Optional[Dict[str, Any]]]:
  """(complete and generated with `want`, the meta found or None)."""
  meta_p = os.path.join(root, "synthetic_meta.json")
  have = None
  if os.path.isfile(meta_p):
    try:
      with open(meta_p) as f:
        have = json.load(f)
    except (OSError, ValueError):
      have = None
  ok = have is not None and all(have.get(k) == v for k, v in want.items()) and os.path.isfile(
      os.path.join(root, synthetic.VERSION, "scene.json"))
  return ok, have


def _generate_locked(data_cfg, root: str, want: Dict[str, Any], progress: bool) -> None:
  """Generates the synthetic set into `root` unless another process does (or did): one process
  generates, the others wait until the dataroot is complete (`fileio.build_dir_locked`)."""
  fileio.build_dir_locked(root, lambda: _synthetic_ready(root, want)[0],
                          lambda tmp: synthetic.generate_from_config(data_cfg, tmp, progress=progress))


def ensure_synthetic_root(data_cfg, workdir: str, progress: bool = True) -> Tuple[str, str]:
  """Returns (dataroot, version) of the synthetic set, generating it when absent or stale.

  Safe for several processes sharing the workdir (one generates, the others wait: `_generate_locked`).
  """
  root = data_cfg.root or os.path.join(workdir, "data")
  want = _synthetic_meta(data_cfg.synthetic)
  ok, have = _synthetic_ready(root, want)
  if not ok:
    if data_cfg.root and have is not None:
      raise ValueError(f"synthetic dataroot {root} was generated with {have}, but the config asks for "
                       f"{want}; point config.data.root elsewhere or delete it")
    _generate_locked(data_cfg, root, want, progress)
  with open(os.path.join(root, "splits.json")) as f:
    splits = json.load(f)
  if int(data_cfg.synthetic.val_scenes) > 0 and not splits.get("val"):
    raise ValueError(f"{root}/splits.json has no val scenes")
  return root, synthetic.VERSION


class Dataset:
  """Random-access samples of one split plus batching (see module docstring)."""

  def __init__(self, data_cfg, split: str, train: bool, infos: List[Dict], workdir: str,
               dataroot: str = "", version: str = "", total_epochs: int = 1,
               progress: bool = True):
    self.cfg = data_cfg
    self.split = split
    self.train = bool(train)
    self.infos = infos
    self.workdir = workdir
    self.dataroot = dataroot
    self.version = version
    self.total_epochs = int(total_epochs)
    self.class_names = list(data_cfg.class_names)
    self.pcr = np.asarray(data_cfg.point_cloud_range, np.float32)
    self.voxel_size = np.asarray(data_cfg.voxel_size, np.float32)
    self.P, self.V, self.M = int(data_cfg.max_points), int(data_cfg.max_voxels), int(data_cfg.max_boxes)
    self.F = int(data_cfg.num_point_features)
    self.seed = int(data_cfg.seed)
    self.max_sweeps = int(data_cfg.max_sweeps)
    self.is_custom = data_cfg.name == "custom"
    if self.F not in (4, 5):
      raise ValueError(f"config.data.num_point_features={self.F}: must be 4 or 5 (x,y,z,i[,dt])")
    if len(infos) == 0:
      raise ValueError(f"split {split!r} has no samples")
    n = len(infos)
    frac = float(data_cfg.subset)
    if not 0.0 < frac <= 1.0:
      raise ValueError(f"config.data.subset={frac} must be in (0, 1]")
    self.indices = seeded_fraction(n, frac, self.seed) if train else np.arange(n)
    lab = float(getattr(data_cfg, "labelled_fraction", 1.0))
    if not 0.0 < lab <= 1.0:
      raise ValueError(f"config.data.labelled_fraction={lab} must be in (0, 1]")
    # Per position of `indices`: the frame's labels are kept (None: every frame, no `labelled` key).
    self.labelled: Optional[np.ndarray] = None
    if train and lab < 1.0:
      self.labelled = np.zeros(len(self.indices), bool)
      self.labelled[seeded_fraction(len(self.indices), lab, self.seed)] = True
    self.tokens = [infos[i]["token"] for i in self.indices]
    self.sampler: Optional[aug.GTSampler] = None
    a = data_cfg.augment
    if self.train and a.enabled and a.gt_sampling:
      db = self._gt_database(progress)
      self.sampler = aug.GTSampler(db, dict(a.sample_groups), self.class_names,
                                   int(a.min_points_in_gt))
    self.stats = collections.Counter()
    self._pool: Optional[cf.ThreadPoolExecutor] = None   # per-sample threads of get_batch
    self._lock = threading.Lock()
    self._ladders = buckets.ladders_from_config(data_cfg)  # None: one static shape

  # ---- samples ---------------------------------------------------------------------------
  def __len__(self) -> int:
    return len(self.indices)

  def info(self, i: int) -> Dict:
    return self.infos[int(self.indices[i])]

  def is_labelled(self, i: int) -> bool:
    """Whether sample i's labels are kept (config.data.labelled_fraction)."""
    return self.labelled is None or bool(self.labelled[i])

  def _raw(self, info: Dict) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    if self.is_custom:
      p4 = custom_fmt.load_custom_points(info["lidar_path"])
      pts = np.concatenate([p4, np.zeros((len(p4), 1), np.float32)], 1)
    else:
      pts = nu.load_info_points(info, self.max_sweeps)
    boxes, labels, _ = nu.filter_gt(info, self.class_names, 1)
    return pts, boxes.astype(np.float32), labels

  def _gt_database(self, progress: bool) -> Dict[str, Dict[str, np.ndarray]]:
    meta = _synthetic_meta(self.cfg.synthetic) if self.cfg.name == "synthetic" else {}
    world_p = os.path.join(self.dataroot, "livox_world_meta.json")
    if self.cfg.name == "custom" and os.path.isfile(world_p):   # a regenerated world: a new key
      with open(world_p) as f:
        meta = json.load(f)
    tokens = [t for i, t in enumerate(self.tokens) if self.is_labelled(i)]
    key = hashlib.md5(json.dumps([tokens, self.max_sweeps, self.class_names, self.dataroot,
                                  self.cfg.name, meta]).encode()).hexdigest()[:12]
    path = os.path.join(self.workdir, "cache", f"gtdb_{self.split}_{key}.npz")
    if os.path.isfile(path):
      return gtdb.load_gt_database(path)
    sub = [self.info(i) for i in range(len(self)) if self.is_labelled(i)]
    db = gtdb.build_gt_database(sub, lambda inf: self._raw(inf)[0],
                                lambda inf: self._raw_gt(inf), self.class_names, progress)
    gtdb.save_gt_database(path, db)
    return db

  def _raw_gt(self, info):
    b, l, _ = nu.filter_gt(info, self.class_names, 1)
    return b, l

  def load_sample(self, i: int, epoch: int = 0, augment: Optional[bool] = None) -> Dict[str, Any]:
    """Sample i (index into this split's subset) -> points (N, F), gt_boxes (K, 9), gt_labels (K,),
    token. Augmented with rng([seed, epoch, i]) when `augment` (default: train)."""
    if not 0 <= i < len(self):
      raise IndexError(f"sample index {i} out of range [0, {len(self)})")
    info = self.info(i)
    pts, boxes, labels = self._raw(info)
    labelled = self.is_labelled(i)
    if not labelled:
      boxes, labels = boxes[:0], labels[:0]
    rng = np.random.default_rng([self.seed, int(epoch), int(i)])
    do_aug = self.train if augment is None else bool(augment)
    a = self.cfg.augment
    if do_aug and a.enabled:
      if labelled and self.sampler is not None and aug.gt_sampling_enabled(epoch, self.total_epochs,
                                                              int(a.fade_epochs)):
        pts, boxes, labels = self.sampler(pts, boxes, labels, rng)
      pts, boxes = aug.global_augment(pts, boxes, rng, flip=tuple(a.flip),
                                      rotation=tuple(a.rotation), scaling=tuple(a.scaling),
                                      translate_std=tuple(a.translate_std))
    out = {"points": pts[:, :self.F].astype(np.float32), "gt_boxes": boxes.astype(np.float32),
           "gt_labels": labels.astype(np.int32), "token": info["token"], "rng": rng}
    if self.labelled is not None:
      out["labelled"] = labelled
    return out

  def __getitem__(self, i: int) -> Dict[str, Any]:
    s = self.load_sample(i, 0, augment=False)
    s.pop("rng")
    return s

  # ---- static shapes ---------------------------------------------------------------------
  def to_static(self, sample: Dict[str, Any], rng: np.random.Generator) -> Dict[str, np.ndarray]:
    """One sample -> fixed-shape arrays (the per-sample slice of a batch.py batch)."""
    pts, boxes, labels = sample["points"], sample["gt_boxes"], sample["gt_labels"]
    lo, hi = self.pcr[:3], self.pcr[3:]
    inside = np.all((pts[:, :3] >= lo) & (pts[:, :3] < hi), axis=1) & np.all(np.isfinite(pts), axis=1)
    pts = pts[inside]
    if len(pts) > self.P:
      self.stats["points_subsampled"] += 1
      sel = np.sort(rng.choice(len(pts), self.P, replace=False))
      pts = pts[sel]
    bmask = np.all((boxes[:, :2] >= lo[:2]) & (boxes[:, :2] < hi[:2]), axis=1)
    boxes, labels = boxes[bmask], labels[bmask]
    if len(boxes) > self.M:
      self.stats["boxes_truncated"] += 1
      boxes, labels = boxes[:self.M], labels[:self.M]
    with warnings.catch_warnings():
      warnings.simplefilter("ignore")
      vox = voxelize(pts, self.pcr, self.voxel_size, self.V)
    if vox.num_dropped_capacity:
      self.stats["voxel_capacity_drops"] += 1
    n, k = len(pts), len(boxes)
    out = {
        "points": np.zeros((self.P, self.F), np.float32),
        "point_mask": np.zeros((self.P,), bool),
        "point_voxel": np.full((self.P,), -1, np.int32),
        "voxel_coords": vox.coords.astype(np.int32),
        "voxel_mask": vox.mask.astype(bool),
        "gt_boxes": np.zeros((self.M, 9), np.float32),
        "gt_labels": np.full((self.M,), -1, np.int32),
        "gt_mask": np.zeros((self.M,), bool),
    }
    out["points"][:n] = pts
    out["point_mask"][:n] = vox.point_voxel >= 0
    out["point_voxel"][:n] = vox.point_voxel
    out["gt_boxes"][:k] = boxes
    out["gt_labels"][:k] = labels
    out["gt_mask"][:k] = True
    if "labelled" in sample:
      out["labelled"] = np.asarray(bool(sample["labelled"]))
    return out

  def get_item(self, i: int, epoch: int = 0, augment: Optional[bool] = None) -> Dict[str, np.ndarray]:
    """Sample i of `epoch` in static shapes, augmented (default: when training)."""
    do_aug = self.train if augment is None else bool(augment)
    s = self.load_sample(i, epoch, augment=do_aug)
    rng = s["rng"] if do_aug else np.random.default_rng([self.seed, _EVAL_SALT, int(i)])
    if do_aug:
      perm = rng.permutation(len(s["points"]))  # OpenPCDet shuffle_points
      s["points"] = s["points"][perm]
    return self.to_static(s, rng)

  def get_batch(self, indices: Sequence[int], epoch: int = 0,
                rng: Optional[np.random.Generator] = None) -> Dict[str, np.ndarray]:
    """Stacks samples `indices` of `epoch` -> a batch dict per ops/batch_spec.py, the samples
    loaded on config.data.num_workers threads when > 1.

    `rng` (the per-step generator train/loop.StepSampler passes) is not drawn from: each sample's
    randomness is `default_rng([data.seed, epoch, i])`, so a process's rows of a batch equal those
    rows of the one-process batch."""
    del rng
    idx = [int(i) for i in indices]
    workers = int(self.cfg.num_workers)
    if workers > 1 and len(idx) > 1:
      with self._lock:
        if self._pool is None:
          self._pool = cf.ThreadPoolExecutor(workers, thread_name_prefix="mambakd-sample")
      items = list(self._pool.map(lambda i: self.get_item(i, epoch), idx))
    else:
      items = [self.get_item(i, epoch) for i in idx]
    return self.stack(items)

  def stack(self, items: Sequence[Dict[str, np.ndarray]]) -> Dict[str, np.ndarray]:
    """Static-shape samples -> one batch, cut to its capacity bucket (data/buckets.py): per batch
    when training; for an evaluation split one rung for the whole split (the smallest that holds
    its largest sample), so evaluating compiles one shape."""
    batch = stack_items(items)
    if self._ladders is not None:
      batch = buckets.bucket_batch(batch, *(self._ladders if self.train else self._split_ladders()))
    return batch

  def _split_ladders(self):
    """One-rung ladders holding every (unaugmented) sample of this split; computed once."""
    with self._lock:
      if getattr(self, "_split_rungs", None) is None:
        vr, pr = self._ladders
        nv = np_ = 0
        for i in range(len(self)):
          it = self.get_item(i, 0, augment=False)
          nv = max(nv, int(np.count_nonzero(it["voxel_mask"])))
          np_ = max(np_, int(np.flatnonzero(it["point_mask"])[-1]) + 1 if it["point_mask"].any() else 0)
        k = max(buckets.rung_index(nv, vr), buckets.rung_index(np_, pr))
        self._split_rungs = ((vr[k],), (pr[k],))
      return self._split_rungs

  def eval_iterator(self, batch_size: int, num_workers: Optional[int] = None
                    ) -> Iterator[Tuple[Dict[str, np.ndarray], List[str]]]:
    """One pass in order, no augmentation -> (batch, tokens). The last batch is padded by
    repeating its last sample; padded entries have token ''. With `num_workers` > 0 (default
    config.data.num_workers) samples load on that many threads, one batch ahead of the caller."""
    if batch_size < 1:
      raise ValueError(f"batch_size={batch_size} must be >= 1")
    workers = max(0, int(self.cfg.num_workers if num_workers is None else num_workers))
    n = len(self)
    starts = list(range(0, n, int(batch_size)))
    load = lambda i: self.get_item(i, 0, augment=False)
    pool = cf.ThreadPoolExecutor(workers, thread_name_prefix="mambakd-eval") if workers else None

    def submit(start: int):
      idx = range(start, min(start + batch_size, n))
      return [pool.submit(load, i) for i in idx] if pool else idx

    try:
      pending = submit(starts[0]) if starts else None
      for k, start in enumerate(starts):
        cur, pending = pending, (submit(starts[k + 1]) if k + 1 < len(starts) else None)
        items = [f.result() for f in cur] if pool else [load(i) for i in cur]
        real = len(items)
        items += [items[-1]] * (batch_size - real)
        yield self.stack(items), self.tokens[start:start + real] + [""] * (batch_size - real)
    finally:
      if pool is not None:
        pool.shutdown(wait=True, cancel_futures=True)


def seeded_fraction(n: int, frac: float, seed: int) -> np.ndarray:
  """Sorted positions of round(frac * n) (at least 1) of n items, drawn with default_rng([seed, 31337]);
  all of them when frac >= 1. The rule of config.data.subset and config.data.labelled_fraction."""
  if frac >= 1.0:
    return np.arange(n)
  k = max(1, int(round(frac * n)))
  return np.sort(np.random.default_rng([seed, 31337]).choice(n, k, replace=False))


def stack_items(items: Sequence[Dict[str, np.ndarray]]) -> Dict[str, np.ndarray]:
  """Static-shape samples -> one uncut batch: BATCH_KEYS, and each OPTIONAL_KEYS key every sample has."""
  keys = list(BATCH_KEYS) + [k for k in OPTIONAL_KEYS if all(k in it for it in items)]
  return {k: np.stack([it[k] for it in items]) for k in keys}


def _infos_cache(workdir: str, tag: Dict[str, Any], build) -> List[Dict]:
  key = hashlib.md5(json.dumps(tag, sort_keys=True).encode()).hexdigest()[:12]
  path = os.path.join(workdir, "cache", f"infos_{tag['split']}_{key}.json")
  if os.path.isfile(path):
    with open(path) as f:
      return nu.infos_from_json(json.load(f))
  infos = build()
  fileio.write_json(path, nu.infos_to_json(infos))  # per-process temporary name: no clash
  return infos


def make_dataset(config, split: str, train: bool, workdir: Optional[str] = None, *,
                 total_epochs: Optional[int] = None, progress: bool = True) -> Dataset:
  """Builds the Dataset of `split` from a full config (or its `data` section).

  Args:
    config: the full config (uses .data and .train.epochs) or config.data.
    split: a split name ("train", "val", or any name in the dataroot's splits.json / ImageSets).
    train: augment + shuffle (and build the GT database) when True.
    workdir: where the synthetic set (default root) and caches live; default ./workdir.
    total_epochs: for the GT-sampling fade; default config.train.epochs (1 when only data given).
  """
  data_cfg = config.data if hasattr(config, "data") and "data" in config else config
  if total_epochs is None:
    total_epochs = int(config.train.epochs) if data_cfg is not config and "train" in config else 1
  workdir = os.path.abspath(workdir or os.path.join(os.getcwd(), "workdir"))
  name = data_cfg.name
  tag = {"name": name, "split": split, "max_sweeps": int(data_cfg.max_sweeps)}
  if name == "synthetic":
    root, version = ensure_synthetic_root(data_cfg, workdir, progress)
    tag.update(root=root, version=version, meta=_synthetic_meta(data_cfg.synthetic))
    infos = _infos_cache(workdir, tag, lambda: nu.load_infos(root, version, split,
                                                              int(data_cfg.max_sweeps), progress))
  elif name == "nuscenes":
    root, version = data_cfg.root, data_cfg.version
    if not root:
      raise ValueError("config.data.root must point at a nuScenes dataroot for name='nuscenes'")
    tag.update(root=os.path.abspath(root), version=version)
    infos = _infos_cache(workdir, tag, lambda: nu.load_infos(root, version, split,
                                                              int(data_cfg.max_sweeps), progress))
  elif name == "custom":
    root, version = data_cfg.root, ""
    if not root and "livox_world" in data_cfg:   # the embedded Livox-Legged-like world (livox scale)
      from mambakd_jax.data import livox_world  # pylint: disable=g-import-not-at-top
      root = livox_world.ensure_world_root(data_cfg, workdir, progress)
    if not root:
      raise ValueError("config.data.root must point at a custom-format root for name='custom'")
    infos = custom_fmt.build_infos(root, split, list(data_cfg.class_names), check_points=False)
  else:
    raise ValueError(f"config.data.name={name!r}: expected 'synthetic', 'nuscenes' or 'custom'")
  return Dataset(data_cfg, split, train, infos, workdir, dataroot=root, version=version,
                 total_epochs=total_epochs, progress=progress)
