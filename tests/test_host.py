"""bench/host.py: the CPU description written into results.json, from /proc/cpuinfo texts."""

import hashlib

from mambakd_jax.bench import host

X86 = """processor\t: 0
model name\t: AMD EPYC 9B14
flags\t\t: fpu sse sse2 avx fma avx2 avx512f
processor\t: 1
model name\t: AMD EPYC 9B14
flags\t\t: avx512f avx2 fma avx sse2 sse fpu
"""
ARM = """processor\t: 0
Features\t: fp asimd evtstrm aes
CPU implementer\t: 0x41
"""


def test_parse_x86_names_model_widest_isa_and_an_order_free_key():
  got = host.parse_cpuinfo(X86)
  assert got["model"] == "AMD EPYC 9B14"
  assert got["vector_isa"] == "avx512f"
  flags = sorted({"fpu", "sse", "sse2", "avx", "fma", "avx2", "avx512f"})
  assert got["isa_key"] == hashlib.sha256(" ".join(flags).encode()).hexdigest()[:12]


def test_a_cpu_without_avx512_gets_another_key():
  no512 = X86.replace(" avx512f", "").replace("avx512f ", "")
  got = host.parse_cpuinfo(no512)
  assert got["vector_isa"] == "avx2"
  assert got["isa_key"] != host.parse_cpuinfo(X86)["isa_key"]


def test_parse_arm_features():
  got = host.parse_cpuinfo(ARM)
  assert got["vector_isa"] == "asimd" and got["isa_key"]


def test_missing_cpuinfo_still_describes_the_host(tmp_path):
  info = host.cpu_info(str(tmp_path / "absent"))
  assert info["model"] and info["cores"] >= 1 and info["isa_key"] == ""
  assert "cores" in host.describe()
