"""Shared pytest setup: headless matplotlib, deterministic hypothesis, a tiny config fixture."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import pytest  # noqa: E402

# The real LiDAR frames of ../shared/data (beside the repository checkout, as in CI).
SHARED_DATA = os.environ.get("MAMBAKD_SHARED_DATA") or os.path.normpath(
    os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data"))
from hypothesis import settings  # noqa: E402

settings.register_profile("ci", deadline=None, max_examples=25, derandomize=True)
settings.load_profile("ci")


@pytest.fixture
def tiny_config():
  from mambakd_jax.config import make_config
  return make_config("tiny", name="tiny")
