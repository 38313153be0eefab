"""deploy/: export -> deserialize in a NEW process -> same outputs; workdir loading; preprocessing.

The real detector takes minutes to compile on a 2-core CPU, so the exported model here is a tiny
stand-in with the same input/output signature (voxel scatter-mean -> Dense -> top-K voxels as
boxes); `export_predict_fn` / `Detector` do not depend on which model is inside.
"""

import json
import os
import subprocess
import sys
import textwrap

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mambakd_jax.deploy import detector as ddet
from mambakd_jax.deploy import export as dexp
from mambakd_jax.data.voxelize import voxelize

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MD = {"class_names": ["car", "pedestrian"], "point_cloud_range": [-8.0, -8.0, -2.0, 8.0, 8.0, 2.0],
      "voxel_size": [0.5, 0.5, 0.5], "max_points": 512, "max_voxels": 600, "num_point_features": 5}
K = 8


class StandIn(nn.Module):
  """Voxel mean of point features -> Dense -> K highest-scoring voxels as boxes."""

  @nn.compact
  def __call__(self, points, point_mask, point_voxel, voxel_coords, voxel_mask):
    v = voxel_coords.shape[0]
    w = point_mask.astype(jnp.float32)
    seg = jnp.where(point_mask, point_voxel, v)
    s = jax.ops.segment_sum(points * w[:, None], seg, v + 1)[:v]
    c = jax.ops.segment_sum(w, seg, v + 1)[:v]
    feat = jnp.concatenate([s / jnp.maximum(c, 1)[:, None], voxel_coords.astype(jnp.float32)], -1)
    h = nn.relu(nn.Dense(16)(feat))
    logits = nn.Dense(2)(h)
    score = jnp.where(voxel_mask, jax.nn.sigmoid(jnp.max(logits, -1)), -1.0)
    top, idx = jax.lax.top_k(score, K)
    size = jnp.exp(nn.Dense(3)(h))[idx]
    xyz = (voxel_coords[idx][:, ::-1].astype(jnp.float32) + 0.5) * 0.5 + jnp.array([-8.0, -8.0, -2.0])
    boxes = jnp.concatenate([xyz, size, jnp.zeros((K, 3))], -1)
    return {"boxes": boxes, "scores": top, "labels": jnp.argmax(logits[idx], -1).astype(jnp.int32),
            "mask": top > 0}


def _cloud(seed=0, n=900):
  rng = np.random.default_rng(seed)
  pts = rng.uniform([-9, -9, -2.5, 0, 0], [9, 9, 2.5, 255, 31], (n, 5)).astype(np.float32)
  pts[:3, 0] = np.nan
  return pts


def _inputs(pts):
  return ddet.prepare_inputs(pts, MD["point_cloud_range"], MD["voxel_size"], MD["max_points"],
                             MD["max_voxels"], MD["num_point_features"])


def _variables(inp):
  args = [inp[k] for k in dexp.INPUT_NAMES]
  return StandIn().init(jax.random.PRNGKey(0), *args)


def _predict_fn(variables):
  return lambda *a: StandIn().apply(variables, *a)


def _run_in_new_process(code: str) -> None:
  env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
             JAX_PLATFORMS="cpu")
  r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True,
                     text=True, timeout=240)
  assert r.returncode == 0, r.stderr[-3000:]


def test_prepare_inputs_matches_voxelize():
  pts = _cloud(1, 2000)
  inp = _inputs(pts)
  r = np.asarray(MD["point_cloud_range"])
  finite = np.all(np.isfinite(pts), 1)
  inside = finite.copy()
  inside[finite] = np.all((pts[finite, :3] >= r[:3]) & (pts[finite, :3] < r[3:]), 1)
  kept = pts[inside]
  assert kept.shape[0] > MD["max_points"]                # exercises the subsample
  sub = kept[np.sort(np.random.default_rng(0).choice(kept.shape[0], MD["max_points"], replace=False))]
  ref = np.zeros_like(sub)
  ref[:, :4] = sub[:, :4]                                # ring column -> time lag 0
  vox = voxelize(ref, MD["point_cloud_range"], MD["voxel_size"], MD["max_voxels"])
  m = vox.point_voxel >= 0
  np.testing.assert_array_equal(inp["point_mask"], m)
  np.testing.assert_allclose(inp["points"][m], ref[m])
  np.testing.assert_array_equal(inp["point_voxel"][m], vox.point_voxel[m])
  np.testing.assert_array_equal(inp["voxel_coords"], vox.coords)
  with pytest.raises(ValueError, match="points must be"):
    _inputs(np.zeros((4, 2), np.float32))


def test_export_roundtrip_in_new_process(tmp_path):
  pts = _cloud()
  inp = _inputs(pts)
  variables = _variables(inp)
  ref = jax.jit(_predict_fn(variables))(*(inp[k] for k in dexp.INPUT_NAMES))
  art = str(tmp_path / "artifact")
  dexp.export_predict_fn(_predict_fn(variables), MD, art)
  md = json.load(open(os.path.join(art, dexp.METADATA_FILE)))
  assert md["class_names"] == MD["class_names"] and md["max_detections"] == K
  assert md["inputs"]["points"]["shape"] == [512, 5]
  np.save(tmp_path / "points.npy", pts)
  _run_in_new_process(f"""
      import sys, numpy as np
      from mambakd_jax.deploy import Detector
      det = Detector.load({art!r})
      bad = [m for m in sys.modules if m.startswith(("mambakd_jax.models", "mambakd_jax.train",
                                                      "mambakd_jax.distill", "flax", "optax"))]
      assert not bad, bad
      pts = np.load({str(tmp_path / 'points.npy')!r})
      raw = det.raw(det.preprocess(pts))
      np.savez({str(tmp_path / 'out.npz')!r}, **raw)
      res = det(pts, score_thresh=0.0)
      assert res["boxes"].shape[1] == 9 and len(res["names"]) == len(res["scores"])
      assert det.last_timing["total_ms"] > 0
  """)
  got = np.load(tmp_path / "out.npz")
  for k in dexp.OUTPUT_NAMES:
    np.testing.assert_allclose(got[k], np.asarray(ref[k]), rtol=1e-6, atol=1e-6)


def test_detector_load_from_workdir(tmp_path, monkeypatch):
  from mambakd_jax.train.checkpoint import Checkpointer
  from mambakd_jax.train.state import TrainState
  import ml_collections
  pts = _cloud(2)
  inp = _inputs(pts)
  variables = _variables(inp)
  # A distilled student's state: params = {"detector": ..., "projector": ...}.
  params = {"detector": variables["params"], "projector": {"w": jnp.ones((2,))}}
  state = TrainState.create(params, optax.sgd(0.1), jax.random.PRNGKey(1))
  run = tmp_path / "run"          # a `--mode run` workdir: its distilled student is the product
  work = run / "student_kd"
  (run / "teacher" / "checkpoints").mkdir(parents=True)
  with Checkpointer(str(work / "checkpoints"), async_save=False) as ck:
    ck.save(7, state, {"note": "test"})
  cfg = ml_collections.ConfigDict({"name": "standin", "scale": "tiny", "data": {
      "class_names": MD["class_names"], "point_cloud_range": MD["point_cloud_range"],
      "voxel_size": MD["voxel_size"], "max_points": MD["max_points"], "max_voxels": MD["max_voxels"],
      "num_point_features": 5, "max_boxes": 4}})
  with open(work / "config.json", "w") as f:
    f.write(cfg.to_json())
  seen = {}

  def fake_predict_fn(config, v):
    seen["config"] = config.name
    seen["keys"] = sorted(v)
    return _predict_fn({"params": v["params"]})

  monkeypatch.setattr(dexp, "detector_predict_fn", fake_predict_fn)
  # The validation of step 7 (pipeline.evaluate) chose per-class operating points: the artifact carries them.
  ops = {"car": {"score": 0.4, "precision": 0.8, "recall": 0.5, "f1": 0.62},
         "pedestrian": {"score": 0.25, "precision": 0.5, "recall": 0.7, "f1": 0.58}}
  with open(work / "eval.json", "w") as f:
    json.dump({"key": "distill@7", "metrics": {"mAP": 0.3, "operating_points": ops}}, f)
  assert dexp.operating_points_of(str(work), 8) == {}            # another step's evaluation: not used
  det = ddet.Detector.load(str(work))
  assert seen == {"config": "standin", "keys": ["params"]}
  assert dexp.is_artifact(str(work / "export"))
  md = json.load(open(work / "export" / dexp.METADATA_FILE))
  assert md["checkpoint_step"] == 7
  assert md["operating_points"] == ops and det.operating_points == ops
  assert det.score_threshold(["Pedestrian"]) == 0.25 and det.score_threshold() == 0.25
  assert det.score_threshold(["car"]) == 0.4 and det.score_threshold(["bicycle"]) == 0.3
  ref = jax.jit(_predict_fn(variables))(*(inp[k] for k in dexp.INPUT_NAMES))
  got = det.raw(inp)
  np.testing.assert_allclose(got["boxes"], np.asarray(ref["boxes"]), atol=1e-6)
  # Second load reuses the artifact (no re-export).
  seen.clear()
  ddet.Detector.load(str(work), warmup=False)
  assert seen == {}
  # The run's workdir loads the same artifact.
  det_run = ddet.Detector.load(str(run), warmup=False)
  assert seen == {} and det_run.metadata["checkpoint_step"] == 7
  with pytest.raises(ValueError, match="neither an exported artifact"):
    ddet.Detector.load(str(tmp_path))


def test_robot_demo_smoke_on_real_frames(tmp_path):
  """experiments/robot_demo.py end to end (stand-in artifact) on the shared real LiDAR frames."""
  sys.path.insert(0, os.path.join(ROOT, "experiments"))
  import robot_demo
  if not os.path.isdir(robot_demo.common.SHARED_DATA):
    pytest.skip(f"real frames not found at {robot_demo.common.SHARED_DATA}")
  inp = _inputs(_cloud())
  art = str(tmp_path / "artifact")
  md = dict(MD, class_names=["car", "pedestrian"])
  dexp.export_predict_fn(_predict_fn(_variables(inp)), md, art)
  out = str(tmp_path / "demo.json")
  assert robot_demo.main(["--model", art, "--repeats", "2", "--score-thresh", "0.0", "--out", out]) == 0
  frames = {f["frame"]: f for f in json.load(open(out))["frames"]}
  assert set(frames) == {"nuscenes", "kitti", "livox"}
  assert frames["nuscenes"]["points"] == 34688 and frames["kitti"]["points"] == 17238
  assert all(f["median_ms"] > 0 for f in frames.values())
  assert frames["nuscenes"]["stop_gt"] in (True, False) and frames["livox"]["stop_gt"] is None
