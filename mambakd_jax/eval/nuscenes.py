"""nuScenes detection evaluation CLI (numpy, same numbers as nuscenes-devkit's DetectionEval).

    python -m mambakd_jax.eval.nuscenes --dataroot D --version v1.0-trainval --split val \
        --results results_nusc.json --output-dir O

`--split` is a predefined devkit split (train, val, test, mini_train, mini_val, train_detect,
train_track; the devkit's version check applies) or a custom split named in a `splits.json`
({"name": [scene names]}) found at `<dataroot>/<version>/splits.json` (the devkit's location) or
`<dataroot>/splits.json` (the synthetic generator's), or given with `--splits-json`. A split named
in a splits.json takes precedence over a predefined name. Writes `metrics_summary.json` (the
devkit's keys + meta) and `metrics_details.json` (the 101-point curves) to the output dir.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any, Dict, Optional, Sequence

import numpy as np

from mambakd_jax.eval import nuscenes_metrics as nm


def serialize_metric_data(mdl: Dict[Any, Dict[str, np.ndarray]]) -> Dict[str, Dict[str, list]]:
  """{(class, dist_th): curves} -> the devkit's metrics_details.json layout."""
  return {f"{c}:{th}": {k: np.asarray(v).tolist() for k, v in md.items()}
          for (c, th), md in mdl.items()}


def run(dataroot: str, version: str, split: str, results: str, output_dir: str,
        config_path: str = "", splits_json: Optional[str] = None,
        verbose: bool = True) -> Dict[str, Any]:
  """Evaluates `results` and writes metrics_summary.json / metrics_details.json; returns summary."""
  cfg = nm.DetectionConfig()
  if config_path:
    with open(config_path) as f:
      cfg = nm.DetectionConfig.from_dict(json.load(f))
  gt = nm.load_nuscenes_gt(dataroot, version, split, cfg, splits_json)
  pred, meta = nm.load_predictions(results, gt, cfg)
  summary = nm.evaluate_boxes(gt.gt, pred, cfg, bike_racks=gt.bike_racks, return_metric_data=True)
  details = serialize_metric_data(summary.pop("metric_data"))
  summary["meta"] = dict(meta)
  os.makedirs(output_dir, exist_ok=True)
  with open(os.path.join(output_dir, "metrics_summary.json"), "w") as f:
    json.dump(summary, f, indent=2)
  with open(os.path.join(output_dir, "metrics_details.json"), "w") as f:
    json.dump(details, f, indent=2)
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
  p.add_argument("--quiet", action="store_true")
  a = p.parse_args(argv)
  try:
    run(a.dataroot, a.version, a.split, a.results, a.output_dir, a.config_path, a.splits_json,
        verbose=not a.quiet)
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
