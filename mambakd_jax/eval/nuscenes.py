"""nuScenes detection evaluation CLI (numpy, same numbers as nuscenes-devkit's DetectionEval).

    python -m mambakd_jax.eval.nuscenes --dataroot D --version v1.0-trainval --split val \
        --results results_nusc.json --output-dir O

`--split` is a predefined devkit split (train, val, test, mini_train, mini_val, train_detect,
train_track; the devkit's version check applies) or a custom split named in a `splits.json`
({"name": [scene names]}) found at `<dataroot>/<version>/splits.json` (the devkit's location) or
`<dataroot>/splits.json` (the synthetic generator's), or given with `--splits-json`. A split named
in a splits.json takes precedence over a predefined name. Writes `metrics_summary.json` (the
devkit's keys + meta) and `metrics_details.json` (the 101-point curves) to the output dir, each
atomically (a temporary file renamed into place).

As in the devkit, the results must cover the split's samples and hold no other sample token; for a
custom split, `--allow-extra-samples` ignores tokens outside it instead. Input errors (a missing or
non-JSON file, a bad submission) print one line `error: ...` and exit with status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any, Dict, Optional, Sequence

import numpy as np

from mambakd_jax import fileio
from mambakd_jax.eval import nuscenes_metrics as nm


def serialize_metric_data(mdl: Dict[Any, Dict[str, np.ndarray]]) -> Dict[str, Dict[str, list]]:
  """{(class, dist_th): curves} -> the devkit's metrics_details.json layout."""
  return {f"{c}:{th}": {k: np.asarray(v).tolist() for k, v in md.items()}
          for (c, th), md in mdl.items()}


def read_json(path: str, what: str) -> Any:
  """The JSON content of `path`; ValueError naming the file when it is missing or not JSON."""
  if os.path.isdir(path):
    raise ValueError(f"{what} {path} is a directory, not a JSON file")
  if not os.path.isfile(path):
    raise ValueError(f"{what} {path} not found")
  try:
    with open(path) as f:
      return json.load(f)
  except (UnicodeDecodeError, json.JSONDecodeError) as e:
    raise ValueError(f"{what} {path} is not valid JSON ({e})") from e


def _write_json(path: str, obj: Any) -> None:
  fileio.write_json(path, obj, indent=2)


def run(dataroot: str, version: str, split: str, results: str, output_dir: str,
        config_path: str = "", splits_json: Optional[str] = None,
        verbose: bool = True, allow_extra_samples: bool = False) -> Dict[str, Any]:
  """Evaluates `results` and writes metrics_summary.json / metrics_details.json; returns summary.

  `allow_extra_samples`: for a custom split, ignore result tokens outside the split (else an error).
  """
  cfg = nm.DetectionConfig()
  if config_path:
    cfg = nm.DetectionConfig.from_dict(read_json(config_path, "detection config"))
  sub = read_json(results, "results file") if isinstance(results, (str, os.PathLike)) else results
  gt = nm.load_nuscenes_gt(dataroot, version, split, cfg, splits_json)
  if gt.custom_split and not allow_extra_samples and isinstance(sub, dict) and isinstance(sub.get("results"), dict):
    extra = sorted(set(sub["results"]) - set(gt.sample_tokens))
    if extra:
      raise ValueError(f"results file {results}: {len(extra)} sample tokens are not in split {split!r} "
                       f"(e.g. {extra[0]}); pass --allow-extra-samples to ignore them")
  try:
    pred, meta = nm.load_predictions(sub, gt, cfg)
  except ValueError as e:
    raise ValueError(f"results file {results}: {e}") from e
  summary = nm.evaluate_boxes(gt.gt, pred, cfg, bike_racks=gt.bike_racks, return_metric_data=True)
  details = serialize_metric_data(summary.pop("metric_data"))
  summary["meta"] = dict(meta)
  os.makedirs(output_dir, exist_ok=True)
  _write_json(os.path.join(output_dir, "metrics_summary.json"), summary)
  _write_json(os.path.join(output_dir, "metrics_details.json"), details)
  if verbose:
    print(f"{len(gt.sample_tokens)} samples, {len(gt.gt)} GT boxes, {len(pred)} predictions "
          f"({'custom' if gt.custom_split else 'predefined'} split {split!r})")
    print(nm.format_summary(summary))
  return summary


def main(argv: Optional[Sequence[str]] = None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--dataroot", required=True)
  p.add_argument("--version", default="v1.0-trainval")
  p.add_argument("--split", default="val")
  p.add_argument("--results", required=True, help="submission JSON")
  p.add_argument("--output-dir", required=True)
  p.add_argument("--config-path", default="", help="devkit-format config JSON (default cvpr_2019)")
  p.add_argument("--splits-json", default=None, help="custom splits.json path")
  p.add_argument("--allow-extra-samples", action="store_true",
                 help="custom split: ignore result sample tokens outside the split")
  p.add_argument("--quiet", action="store_true")
  a = p.parse_args(argv)
  try:
    run(a.dataroot, a.version, a.split, a.results, a.output_dir, a.config_path, a.splits_json,
        verbose=not a.quiet, allow_extra_samples=a.allow_extra_samples)
  except (ValueError, OSError) as e:
    print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
