"""The experiments' shared command-line helpers (experiments/common.py)."""

import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments"))
import common  # noqa: E402


@pytest.mark.parametrize("arg, seeds", [("3", [0, 1, 2]), ("2", [0, 1]), ("2,", [2]), ("1,2", [1, 2]),
                                         (" 0, 4 ", [0, 4])])
def test_parse_seeds_reads_a_count_or_a_list_and_says_which(arg, seeds, capsys):
  assert common.parse_seeds(arg) == seeds
  assert f"seeds {seeds}" in capsys.readouterr().err


@pytest.mark.parametrize("arg", ["0", "-1", ",", "1,-2"])
def test_parse_seeds_rejects_empty_and_negative(arg):
  with pytest.raises(ValueError, match="--seeds"):
    common.parse_seeds(arg)
