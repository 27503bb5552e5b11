"""The arithmetic of float32 matrix products on the CPU: bfloat16 inputs (AMX) or IEEE float32."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

from mrnetvlad.errors import MRNetVLADError

#: ``matmul_dtype`` -> oneDNN's arithmetic for float32 products (``torch.backends.mkldnn.matmul.fp32_precision``):
#: ``bfloat16`` rounds the inputs to bfloat16 and accumulates and writes float32 (AMX where the
#: CPU has it; elsewhere oneDNN keeps float32), ``float32`` is plain IEEE float32.
MATMUL_DTYPES = {"bfloat16": "bf16", "float32": "ieee"}


@contextmanager
def matmul_precision(dtype: str) -> Iterator[None]:
    """Float32 products inside run with ``dtype``'s arithmetic (``MATMUL_DTYPES``). The oneDNN
    setting is process-wide: it is restored on leaving, and other threads' products in between
    share it."""
    if dtype not in MATMUL_DTYPES:
        raise MRNetVLADError(f"rerank matmul_dtype {dtype!r}: expected one of {', '.join(MATMUL_DTYPES)}")
    knob = getattr(getattr(torch.backends, "mkldnn", None), "matmul", None)
    if knob is None or not hasattr(knob, "fp32_precision"):  # an older torch: float32 throughout
        yield
        return
    old = knob.fp32_precision
    knob.fp32_precision = MATMUL_DTYPES[dtype]
    try:
        yield
    finally:
        knob.fp32_precision = old
