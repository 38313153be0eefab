"""The batch spec, re-exported for data-side callers; it lives in ops/batch_spec.py so that
models/ need not import data/."""

from mambakd_jax.ops.batch_spec import BATCH_KEYS, OPTIONAL_KEYS, check_batch

__all__ = ["BATCH_KEYS", "OPTIONAL_KEYS", "check_batch"]
