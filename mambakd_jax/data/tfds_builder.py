"""A tensorflow-datasets builder for the preprocessed samples, written without TensorFlow.

The builder uses `file_format='array_record'`, so preparing needs no TF and the result is read
with `tfds.data_source(...)` (random access, TF-free) or fed to grain. `tfds.load` / `as_dataset`
need TF and are not supported for array_record files.

    from mambakd_jax.data import pipeline, tfds_builder
    splits = {"train": pipeline.make_dataset(cfg, "train", False, wd),
              "val": pipeline.make_dataset(cfg, "val", False, wd)}
    tfds_builder.prepare(splits, data_dir)
    src = tfds.data_source("mambakd_samples", split="train", data_dir=data_dir)
    src[0]  # {"points": (N, 5) float32, "gt_boxes": (K, 9), "gt_labels": (K,), "token": bytes}

A record is the un-augmented sample of `Dataset.__getitem__`: the multi-sweep cloud in the key-frame
lidar frame (x, y, z, intensity, time lag) and the filtered GT boxes / labels.
"""

from __future__ import annotations

from typing import Dict, Optional

import numpy as np
import tensorflow_datasets as tfds

NAME = "mambakd_samples"


class MambakdSamples(tfds.core.GeneratorBasedBuilder):
  """Preprocessed LiDAR samples (points, GT boxes, labels, token)."""

  VERSION = tfds.core.Version("1.0.0")
  RELEASE_NOTES = {"1.0.0": "Initial release."}

  def __init__(self, *, sources: Optional[Dict[str, object]] = None, num_point_features: int = 5,
               **kwargs):
    self._sources = sources or {}
    self._num_point_features = int(num_point_features)
    super().__init__(**kwargs)

  def _info(self) -> tfds.core.DatasetInfo:
    return tfds.core.DatasetInfo(
        builder=self,
        description="mambakd_jax preprocessed LiDAR samples (key-frame lidar frame).",
        features=tfds.features.FeaturesDict({
            "points": tfds.features.Tensor(shape=(None, self._num_point_features), dtype=np.float32),
            "gt_boxes": tfds.features.Tensor(shape=(None, 9), dtype=np.float32),
            "gt_labels": tfds.features.Tensor(shape=(None,), dtype=np.int32),
            "token": tfds.features.Text(),
        }),
        supervised_keys=None,
        disable_shuffling=True,
    )

  def _split_generators(self, dl_manager):
    del dl_manager
    if not self._sources:
      raise ValueError("MambakdSamples needs sources={split: Dataset} to be prepared")
    return {name: self._generate_examples(ds) for name, ds in self._sources.items()}

  def _generate_examples(self, ds):
    for i in range(len(ds)):
      s = ds[i]
      yield s["token"], {
          "points": np.asarray(s["points"], np.float32),
          "gt_boxes": np.asarray(s["gt_boxes"], np.float32).reshape(-1, 9),
          "gt_labels": np.asarray(s["gt_labels"], np.int32).reshape(-1),
          "token": s["token"],
      }


def prepare(sources: Dict[str, object], data_dir: str) -> MambakdSamples:
  """Writes the splits `sources` ({split name: Dataset}) as array_record files under data_dir."""
  feats = {int(getattr(ds, "F", 5)) for ds in sources.values()}
  if len(feats) != 1:
    raise ValueError(f"all splits must have the same point feature count, got {sorted(feats)}")
  b = MambakdSamples(sources=sources, num_point_features=feats.pop(), data_dir=data_dir,
                     file_format="array_record")
  b.download_and_prepare()
  return b


def data_source(data_dir: str, split: str):
  """Random-access reader of a prepared split (no TF needed)."""
  return tfds.data_source(NAME, split=split, data_dir=data_dir)
