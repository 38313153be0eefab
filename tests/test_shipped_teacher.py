"""The demo teacher shipped in mambakd_jax/assets/teacher_demo (made by experiments/ship_teacher.py):
it is the teacher of the main job's default config, it restores, and its validation mAP on the first
samples of the default synthetic data is the recorded one."""

import json
import os

import pytest

from mambakd_jax import pipeline

SHIPPED = os.path.join(pipeline.ASSETS, "teacher_demo")
pytestmark = pytest.mark.skipif(not os.path.isdir(SHIPPED), reason="no shipped demo teacher")


def _record():
  with open(os.path.join(SHIPPED, "metrics.json")) as f:
    return json.load(f)


def test_shipped_teacher_is_the_default_teacher():
  cfg = pipeline.load_config_file("student_h")
  assert cfg.teacher.ckpt == pipeline.BUILTIN + "teacher_demo"
  assert pipeline.shipped_differences(pipeline.teacher_config(cfg), SHIPPED) == []
  size = sum(os.path.getsize(os.path.join(r, n)) for r, _, ns in os.walk(SHIPPED) for n in ns)
  assert size < 20 * 2 ** 20


def test_changed_data_trains_the_teacher_instead():
  cfg = pipeline.load_config_file("student_h")
  t_cfg = pipeline.teacher_config(cfg)
  t_cfg.data.synthetic.scenes = int(t_cfg.data.synthetic.scenes) + 1
  assert pipeline.shipped_differences(t_cfg, SHIPPED) == ["data.synthetic.scenes"]


@pytest.mark.slow
def test_shipped_teacher_recorded_validation_map(tmp_path):
  rec = _record()
  cfg = pipeline.teacher_config(pipeline.load_config_file("student_h"))
  step, variables = pipeline.restore_model(cfg, SHIPPED)
  assert step == rec["step"]
  _, val_ds = pipeline.datasets(cfg, str(tmp_path))
  n = int(rec["check"]["max_samples"])
  m = pipeline.evaluate(cfg, variables, val_ds, max_samples=n)
  assert m["num_samples"] == n
  assert rec["check"]["mAP"] >= 0.2      # the teacher detects
  # Another CPU may round the forward differently, which can move a detection across a threshold.
  assert abs(m["mAP"] - rec["check"]["mAP"]) <= 0.01, (m["mAP"], rec["check"])
