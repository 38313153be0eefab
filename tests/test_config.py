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
