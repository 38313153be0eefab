"""Config schema: scales, pruning multipliers, and overrides that would be silently ignored."""

import pytest

from mambakd_jax.config import check_pruning, make_config


def test_pruning_scales_widths_from_the_teacher():
  t, h = make_config("nuscenes"), make_config("nuscenes", width_3db=0.75, width_bb=0.5, width_dh=0.5)
  assert h.model.backbone3d.feature_dim == 0.75 * t.model.backbone3d.feature_dim == 96
  assert h.model.bev.num_filters == [x // 2 for x in t.model.bev.num_filters]
  assert h.model.head.hidden_channel == t.model.head.hidden_channel // 2


def test_bad_scale_and_multiplier_raise():
  with pytest.raises(ValueError, match="unknown config scale"):
    make_config("huge")
  with pytest.raises(ValueError, match="must be in"):
    make_config("demo", width_bb=1.5)


def test_overriding_pruning_after_build_is_an_error_not_a_no_op():
  c = make_config("demo", width_3db=0.75)
  check_pruning(c)
  c.model.pruning.width_3db = 0.5
  with pytest.raises(ValueError, match="overridden"):
    check_pruning(c)


def test_livox_scales():
  """`livox`: the demo's models on a grid of the demo's shape around the robot (what the window shapes
  assume), custom data with the paper's 3 classes; `livox_paper`: the paper's widths on the 76.8 m grid."""
  import numpy as np
  from mambakd_jax.config import LIVOX_CLASSES
  demo, lv, lp, nus = (make_config(s) for s in ("demo", "livox", "livox_paper", "nuscenes"))

  def grid(c):
    r = np.asarray(c.data.point_cloud_range)
    return tuple(np.round((r[3:] - r[:3]) / np.asarray(c.data.voxel_size)).astype(int))

  assert grid(lv) == grid(demo) == (128, 128, 16)
  assert lv.model.to_dict() == demo.model.to_dict()
  assert lv.train.batch_size == demo.train.batch_size and lv.train.steps == demo.train.steps
  assert grid(lp) == (256, 256, 32)
  assert lp.model.to_dict() == nus.model.to_dict()
  for c in (lv, lp):
    assert c.data.name == "custom" and list(c.data.class_names) == list(LIVOX_CLASSES)
  # The world's objects are placed within the grid (labels outside its xy extent are dropped).
  assert lv.data.livox_world.place_radius <= 0.5 * (lv.data.point_cloud_range[3] - lv.data.point_cloud_range[0]) + 1
  assert lv.teacher.ckpt == "builtin:teacher_livox"
