"""The XLA:CPU flags mambakd_jax sets on import (mambakd_jax/xla_flags.py)."""

import os
import subprocess
import sys

from mambakd_jax import xla_flags


def test_with_cpu_flags_appends_only_absent_names():
  assert xla_flags.with_cpu_flags("") == "--xla_cpu_use_fusion_emitters=false"
  assert xla_flags.with_cpu_flags(" --a=1 ") == "--a=1 --xla_cpu_use_fusion_emitters=false"
  kept = "--xla_cpu_use_fusion_emitters=true --b"
  assert xla_flags.with_cpu_flags(kept) == kept, "the user's value of a flag wins"
  assert xla_flags.with_cpu_flags("--x=1", ("--x=2", "--y=3")) == "--x=1 --y=3"


def test_apply_and_opt_out():
  env = {"XLA_FLAGS": "--a=1"}
  assert xla_flags.apply(env) == {"XLA_FLAGS": "--a=1 --xla_cpu_use_fusion_emitters=false"}
  assert xla_flags.apply(env) == {}, "idempotent"
  off = {xla_flags.OPT_OUT: "0"}
  assert xla_flags.apply(off) == {} and "XLA_FLAGS" not in off


def _run(code: str, **env) -> str:
  e = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", xla_flags.OPT_OUT)}
  e.update(env)
  p = subprocess.run([sys.executable, "-c", code], env=e, capture_output=True, text=True, timeout=120)
  assert p.returncode == 0, p.stderr[-2000:]
  return p.stdout.strip()


def test_import_sets_the_flag_before_the_backend_reads_it():
  """In a fresh process, importing mambakd_jax puts the flag in XLA_FLAGS, and XLA accepts it when
  the backend starts (an unknown flag would abort the process)."""
  code = ("import os, mambakd_jax, jax, jax.numpy as jnp\n"
          "from mambakd_jax import xla_flags\n"
          "assert not xla_flags.backends_initialized()\n"
          "print(float(jax.jit(lambda x: jnp.cos(x).sum())(jnp.ones(8))))\n"
          "assert xla_flags.backends_initialized()\n"
          "print(os.environ['XLA_FLAGS'])")
  out = _run(code).splitlines()
  assert abs(float(out[0]) - 8 * 0.5403023) < 1e-4
  assert out[1] == "--xla_cpu_use_fusion_emitters=false"
  assert _run("import os, mambakd_jax; print(os.environ.get('XLA_FLAGS', ''))",
              **{xla_flags.OPT_OUT: "0"}) == ""
