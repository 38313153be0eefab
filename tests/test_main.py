"""main.py: `--mode params` JSON for every config, the CLI's JSON line, and a tiny end-to-end `run`."""

import glob
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIGS = sorted(glob.glob(os.path.join(ROOT, "configs", "*.py")))


def _env():
  env = dict(os.environ)
  env["JAX_PLATFORMS"] = "cpu"
  env["MAMBAKD_NO_PROGRESS"] = "1"
  env["PYTHONPATH"] = os.pathsep.join([ROOT, env.get("PYTHONPATH", "")])
  return env


def _json_line(stdout: str) -> dict:
  lines = [l for l in stdout.strip().splitlines() if l.startswith("{")]
  assert len(lines) == 1, stdout
  return json.loads(lines[0])


def test_params_mode_for_every_config():
  """mode_params on every configs/*.py (in-process; the CLI path is covered below)."""
  from mambakd_jax import main, pipeline
  assert len(CONFIGS) >= 9
  counts = {}
  for path in CONFIGS:
    cfg = pipeline.load_config_file(path, "tiny")
    r = main.mode_params(cfg)
    json.dumps(r)
    assert r["params"] > 0 and sum(r["by_module"].values()) == r["params"]
    counts[os.path.basename(path)[:-3]] = r["params"]
  if "teacher" in counts and "student_h" in counts:
    assert counts["student_h"] < counts["teacher"]


def test_cli_params_json_line(tmp_path):
  r = subprocess.run([sys.executable, "-m", "mambakd_jax.main", "--config", "configs/student_h.py:tiny",
                      "--mode", "params", "--workdir", str(tmp_path)], cwd=ROOT, env=_env(),
                     capture_output=True, text=True, timeout=300)
  assert r.returncode == 0, r.stderr[-3000:]
  out = _json_line(r.stdout)
  assert out["mode"] == "params" and out["config"] == "student_h" and out["params"] > 0


def test_cli_rejects_unknown_mode(tmp_path):
  r = subprocess.run([sys.executable, "-m", "mambakd_jax.main", "--config", "configs/student_h.py:tiny",
                      "--mode", "fly"], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=120)
  assert r.returncode != 0 and "mode" in r.stderr


@pytest.mark.slow
def test_tiny_end_to_end_run(tmp_path):
  """The whole pipeline at scale "tiny" (3 detectors trained 4 steps each, evaluated), then a re-run
  that resumes instead of retraining, then predict. XLA compilation dominates; LLVM -O0 roughly halves it."""
  wd = tmp_path / "wd"
  env = _env()
  env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
  env["MAMBAKD_XLA_CACHE"] = str(tmp_path / "xla")
  cmd = [sys.executable, "-m", "mambakd_jax.main", "--config", "configs/student_h.py:tiny", "--workdir", str(wd)]
  r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1500)
  assert r.returncode == 0, r.stderr[-4000:]
  assert "child process compiled the run's steps" in r.stderr   # config.run.precompile "process"
  out = _json_line(r.stdout)
  assert out["mode"] == "run"
  models = out["models"]
  assert set(models) == {"teacher", "student", "student_kd"}
  for m in models.values():
    assert 0.0 <= m["mAP"] <= 1.0 and 0.0 <= m["NDS"] <= 1.0 and m["params"] > 0 and m["latency_ms"] > 0
  assert models["student"]["params"] < models["teacher"]["params"]
  for d in ("teacher", "student", "student_kd"):
    assert glob.glob(str(wd / d / "checkpoints" / "*")), d
    assert (wd / d / "metrics.jsonl").exists() and (wd / d / "config.json").exists()
  assert (wd / "results.json").exists() and (wd / "data").is_dir()
  assert out["host"]["cores"] >= 1 and out["host"]["model"]   # which machine the numbers came from
  # Re-running resumes: no training step is repeated, the cached evaluations are reused.
  r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
  assert r.returncode == 0, r.stderr[-4000:]
  again = _json_line(r.stdout)["models"]
  for k in models:
    assert again[k]["mAP"] == models[k]["mAP"]
  for d in ("teacher", "student", "student_kd"):
    steps = [json.loads(l)["step"] for l in open(wd / d / "metrics.jsonl") if '"split": "epoch"' not in l]
    assert len(steps) == len(set(steps)), d     # every step logged exactly once across both runs
  # Predict with the trained student, on a frame of the synthetic set.
  frame = sorted(glob.glob(str(wd / "data" / "samples" / "LIDAR_TOP" / "*.bin")))[0]
  r = subprocess.run(cmd + ["--mode", "predict", "--points", frame], cwd=ROOT, env=env, capture_output=True,
                     text=True, timeout=600)
  assert r.returncode == 0, r.stderr[-4000:]
  p = _json_line(r.stdout)
  assert not p["fresh_weights"]
  assert p["bev_picture"].endswith(".png") and os.path.getsize(p["bev_picture"]) > 1000
  dets = json.load(open(p["output"]))["detections"]
  for d in dets:
    assert set(d) >= {"center", "size", "yaw", "velocity", "class_name", "score"}
