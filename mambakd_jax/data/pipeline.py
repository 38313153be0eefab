"""The input pipeline: info records -> augmented samples -> static-shape batches (data/batch.py).

    ds = make_dataset(config, "train", train=True, workdir=wd)
    it = ds.iterator(batch_size=2)          # infinite, epoch-seeded shuffling, thread-pool loading
    batch = next(it); state = it.get_state()  # JSON-able; it2 = ds.iterator(2); it2.set_state(state)
    for batch, tokens in make_dataset(config, "val", train=False, workdir=wd).eval_iterator(2): ...

Determinism: sample i of epoch e is processed with `np.random.default_rng([seed, e, i])`, the epoch
order with `default_rng([seed, 7919, e])`, so batches depend only on (seed, epoch, step), never on
worker count or timing. Points are cropped to the half-open point-cloud range; clouds over
P = max_points are subsampled without replacement (train: a random subset; eval: a fixed-seed
subset); boxes are kept when their centre lies inside the xy range and beyond M = max_boxes the
first M are kept. Prepared infos and the GT database are cached in `<workdir>/cache`.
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
from mambakd_jax.data.batch import BATCH_KEYS
from mambakd_jax.data.voxelize import voxelize

_ORDER_SALT = 7919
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
    if train and frac < 1.0:
      k = max(1, int(round(frac * n)))
      self.indices = np.sort(np.random.default_rng([self.seed, 31337]).choice(n, k, replace=False))
    else:
      self.indices = np.arange(n)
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
    key = hashlib.md5(json.dumps([self.tokens, self.max_sweeps, self.class_names, self.dataroot,
                                  self.cfg.name, meta]).encode()).hexdigest()[:12]
    path = os.path.join(self.workdir, "cache", f"gtdb_{self.split}_{key}.npz")
    if os.path.isfile(path):
      return gtdb.load_gt_database(path)
    sub = [self.infos[i] for i in self.indices]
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
    rng = np.random.default_rng([self.seed, int(epoch), int(i)])
    do_aug = self.train if augment is None else bool(augment)
    a = self.cfg.augment
    if do_aug and a.enabled:
      if self.sampler is not None and aug.gt_sampling_enabled(epoch, self.total_epochs,
                                                              int(a.fade_epochs)):
        pts, boxes, labels = self.sampler(pts, boxes, labels, rng)
      pts, boxes = aug.global_augment(pts, boxes, rng, flip=tuple(a.flip),
                                      rotation=tuple(a.rotation), scaling=tuple(a.scaling),
                                      translate_std=tuple(a.translate_std))
    return {"points": pts[:, :self.F].astype(np.float32), "gt_boxes": boxes.astype(np.float32),
            "gt_labels": labels.astype(np.int32), "token": info["token"], "rng": rng}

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
    """Stacks samples `indices` of `epoch` -> a batch dict per data/batch.py. `rng` is unused
    (per-sample generators come from (seed, epoch, index)); accepted for the contract."""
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
    batch = {k: np.stack([it[k] for it in items]) for k in BATCH_KEYS}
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
        k = max(buckets.rung_index(nv, vr), buckets.rung_index(np_, pr, headroom=1.0))
        self._split_rungs = ((vr[k],), (pr[k],))
      return self._split_rungs

  def __getstate__(self):
    """Picklable (for grain's worker processes): drops the thread pool and lock."""
    st = dict(self.__dict__)
    st["_pool"], st["_lock"] = None, None
    return st

  def __setstate__(self, st):
    self.__dict__.update(st)
    self._lock = threading.Lock()

  def as_grain(self, batch_size: int, epoch: int, *, shuffle: Optional[bool] = None,
               drop_remainder: Optional[bool] = None):
    """One epoch as a `grain.MapDataset` of batch dicts (same batches as `iterator`).

    For worker processes: `ds.as_grain(2, e).to_iter_dataset().mp_prefetch(
    grain.MultiprocessingOptions(num_workers=2))` (spawned workers: call it under
    `if __name__ == "__main__":`); its iterator has grain's JSON-able get_state/set_state.
    """
    import grain  # pylint: disable=g-import-not-at-top
    shuffle = self.train if shuffle is None else shuffle
    drop = self.train if drop_remainder is None else drop_remainder
    order = self.epoch_order(epoch, shuffle).tolist()
    return (grain.MapDataset.source(order).map(_ItemFn(self, int(epoch)))
            .batch(int(batch_size), drop_remainder=drop, batch_fn=_stack_items))

  # ---- iteration -------------------------------------------------------------------------
  def epoch_order(self, epoch: int, shuffle: bool) -> np.ndarray:
    n = len(self)
    if not shuffle:
      return np.arange(n)
    return np.random.default_rng([self.seed, _ORDER_SALT, int(epoch)]).permutation(n)

  def steps_per_epoch(self, batch_size: int, drop_remainder: bool = True) -> int:
    n = len(self)
    return n // batch_size if drop_remainder else -(-n // batch_size)

  def iterator(self, batch_size: int, *, shuffle: Optional[bool] = None,
               drop_remainder: Optional[bool] = None, num_workers: Optional[int] = None,
               num_epochs: Optional[int] = None, prefetch: int = 2) -> "BatchIterator":
    """Batches over epochs (infinite when num_epochs is None). Defaults: shuffle and drop the
    remainder when training."""
    return BatchIterator(self, batch_size,
                         shuffle=self.train if shuffle is None else shuffle,
                         drop_remainder=self.train if drop_remainder is None else drop_remainder,
                         num_workers=int(self.cfg.num_workers if num_workers is None else num_workers),
                         num_epochs=num_epochs, prefetch=prefetch)

  def eval_iterator(self, batch_size: int, num_workers: Optional[int] = None
                    ) -> Iterator[Tuple[Dict[str, np.ndarray], List[str]]]:
    """One pass in order, no augmentation -> (batch, tokens). The last batch is padded by
    repeating its last sample; padded entries have token ''."""
    it = BatchIterator(self, batch_size, shuffle=False, drop_remainder=False,
                       num_workers=int(self.cfg.num_workers if num_workers is None else num_workers),
                       num_epochs=1, prefetch=2, force_eval=True)
    for batch, idx in it.iter_with_indices():
      yield batch, [self.tokens[i] if i >= 0 else "" for i in idx]


class _ItemFn:
  """Picklable map function: sample index -> static-shape sample of a fixed epoch."""

  def __init__(self, ds: Dataset, epoch: int):
    self.ds, self.epoch = ds, epoch

  def __call__(self, i: int) -> Dict[str, np.ndarray]:
    return self.ds.get_item(int(i), self.epoch)


def _stack_items(items: Sequence[Dict[str, np.ndarray]]) -> Dict[str, np.ndarray]:
  return {k: np.stack([it[k] for it in items]) for k in BATCH_KEYS}


class BatchIterator:
  """Deterministic batches with a JSON-able position (`get_state` / `set_state`)."""

  def __init__(self, ds: Dataset, batch_size: int, *, shuffle: bool, drop_remainder: bool,
               num_workers: int, num_epochs: Optional[int], prefetch: int = 2,
               force_eval: bool = False):
    if batch_size < 1:
      raise ValueError(f"batch_size={batch_size} must be >= 1")
    if drop_remainder and len(ds) < batch_size:
      raise ValueError(f"split {ds.split!r} has {len(ds)} samples, fewer than batch_size={batch_size}")
    self.ds = ds
    self.batch_size = int(batch_size)
    self.shuffle = bool(shuffle)
    self.drop_remainder = bool(drop_remainder)
    self.num_workers = max(0, int(num_workers))
    self.num_epochs = num_epochs
    self.prefetch = max(1, int(prefetch))
    self.force_eval = force_eval
    self.epoch = 0
    self.step = 0          # batches already produced in `epoch`
    self._pool: Optional[cf.ThreadPoolExecutor] = None
    self._queue: collections.deque = collections.deque()
    self._next_plan = (0, 0)

  @property
  def steps_per_epoch(self) -> int:
    return self.ds.steps_per_epoch(self.batch_size, self.drop_remainder)

  def get_state(self) -> Dict[str, Any]:
    return {"epoch": int(self.epoch), "step": int(self.step), "seed": self.ds.seed,
            "batch_size": self.batch_size, "num_samples": len(self.ds)}

  def set_state(self, state: Dict[str, Any]) -> None:
    for k in ("epoch", "step"):
      if k not in state:
        raise ValueError(f"iterator state lacks {k!r}: {state}")
    if state.get("batch_size", self.batch_size) != self.batch_size:
      raise ValueError(f"iterator state has batch_size {state['batch_size']}, this iterator {self.batch_size}")
    if state.get("num_samples", len(self.ds)) != len(self.ds):
      raise ValueError(f"iterator state was for {state['num_samples']} samples, dataset has {len(self.ds)}")
    self._drain()
    self.epoch, self.step = int(state["epoch"]), int(state["step"])
    self._next_plan = (self.epoch, self.step)

  def _plan(self, epoch: int, step: int) -> Tuple[np.ndarray, np.ndarray]:
    order = self.ds.epoch_order(epoch, self.shuffle)
    sl = order[step * self.batch_size:(step + 1) * self.batch_size]
    idx = sl.copy()
    valid = np.ones(len(sl), bool)
    if len(sl) < self.batch_size:
      pad = self.batch_size - len(sl)
      idx = np.concatenate([sl, np.full(pad, sl[-1])])
      valid = np.concatenate([valid, np.zeros(pad, bool)])
    return idx, np.where(valid, idx, -1)

  def _advance(self, epoch: int, step: int) -> Optional[Tuple[int, int]]:
    """(epoch, step) of the batch after (epoch, step); None when finished."""
    step += 1
    if step >= self.steps_per_epoch:
      epoch, step = epoch + 1, 0
    if self.num_epochs is not None and epoch >= self.num_epochs:
      return None
    return epoch, step

  def _make(self, epoch: int, step: int):
    idx, marked = self._plan(epoch, step)
    if self.force_eval:
      items = [self.ds.get_item(int(i), 0, augment=False) for i in idx]
    else:
      items = [self.ds.get_item(int(i), epoch) for i in idx]
    return self.ds.stack(items), marked

  def _fill(self) -> None:
    if self.num_workers > 0 and self._pool is None:
      self._pool = cf.ThreadPoolExecutor(self.num_workers, thread_name_prefix="mambakd-data")
    depth = self.prefetch * max(1, self.num_workers)
    while len(self._queue) < depth and self._next_plan is not None:
      e, s = self._next_plan
      if self.num_epochs is not None and e >= self.num_epochs:
        self._next_plan = None
        break
      if self.steps_per_epoch == 0:
        self._next_plan = None
        break
      fut = self._pool.submit(self._make, e, s) if self._pool else None
      self._queue.append((e, s, fut))
      self._next_plan = self._advance(e, s)

  def _drain(self) -> None:
    while self._queue:
      _, _, fut = self._queue.popleft()
      if fut is not None:
        fut.cancel()
    self._next_plan = (self.epoch, self.step)

  def _next_with_indices(self):
    self._fill()
    if not self._queue:
      raise StopIteration
    e, s, fut = self._queue.popleft()
    batch, marked = fut.result() if fut is not None else self._make(e, s)
    nxt = self._advance(e, s)
    if nxt is None:
      self.epoch, self.step = (self.num_epochs, 0)
    else:
      self.epoch, self.step = nxt
    return batch, marked

  def __iter__(self) -> "BatchIterator":
    return self

  def __next__(self) -> Dict[str, np.ndarray]:
    return self._next_with_indices()[0]

  def iter_with_indices(self):
    while True:
      try:
        yield self._next_with_indices()
      except StopIteration:
        self.close()
        return

  def close(self) -> None:
    self._drain()
    if self._pool is not None:
      self._pool.shutdown(wait=True, cancel_futures=True)
      self._pool = None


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
