"""Shared pytest setup: headless matplotlib, deterministic hypothesis, a tiny config fixture."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import pytest  # noqa: E402

# The real LiDAR frames kept in the repository (sources and licences: tests/data/README.md).
DATA_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data")
SHARED_DATA = DATA_DIR   # older name, still imported by some tests
from hypothesis import settings  # noqa: E402

settings.register_profile("ci", deadline=None, max_examples=25, derandomize=True)
settings.load_profile("ci")


@pytest.fixture
def tiny_config():
  from mambakd_jax.config import make_config
  return make_config("tiny", name="tiny")


def _shared_compilation_cache() -> None:
  """One persistent XLA cache for the whole test session (all xdist workers and the `main` subprocesses):
  tests that build the same tiny detectors load each other's executables instead of recompiling."""
  import tempfile
  path = os.environ.setdefault("MAMBAKD_XLA_CACHE", os.path.join(tempfile.gettempdir(), "mambakd_jax_test_xla"))
  from mambakd_jax.compile_cache import enable_compilation_cache
  enable_compilation_cache(path)


_shared_compilation_cache()


def _malloc_tunables() -> None:
  """xdist workers and the `main` subprocesses start with the glibc malloc tunables that
  `python -m mambakd_jax.main` re-executes itself with (mambakd_jax/hostmem.py): set here, in the
  controller, before the workers are spawned."""
  from mambakd_jax.hostmem import malloc_env
  env = malloc_env()
  if env is not None:
    os.environ["GLIBC_TUNABLES"] = env["GLIBC_TUNABLES"]


_malloc_tunables()
