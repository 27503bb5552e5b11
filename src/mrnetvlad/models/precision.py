"""Numeric precision of the encoder: fp32, or bf16 where the hardware computes it natively.

The backbone's convolutions are ~99% of the work; on CPUs with AMX-BF16 or AVX512-BF16 (Intel
Sapphire Rapids and later, AMD Zen 4) and on GPUs with bf16 units they run several times faster
under ``torch.autocast(dtype=torch.bfloat16)``. The NetVLAD aggregation and normalisations stay
fp32 (their inputs are converted back): they are cheap, and the soft-assignment and residual
sums are where rounding would move descriptors. ``auto`` picks bf16 exactly where it is native;
``bf16`` asked for elsewhere still runs (emulated, slower than fp32) and says so once.
"""

from __future__ import annotations

import contextlib
import functools
import logging
from collections.abc import Iterator
from pathlib import Path

import torch

from mrnetvlad.errors import MRNetVLADError

log = logging.getLogger(__name__)

PRECISIONS = ("fp32", "bf16", "auto")
#: what commands accept: int8 runs exported graphs (mrnetvlad.models.int8) instead of the encoder
COMMAND_PRECISIONS = (*PRECISIONS, "int8")
_CPU_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


@functools.cache
def cpu_has_native_bf16() -> bool:
    """True when the CPU advertises AMX-BF16 or AVX512-BF16 (Linux ``/proc/cpuinfo`` flags)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    flags = set()
    for line in text.splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[1].split())
            break
    return any(f in flags for f in _CPU_BF16_FLAGS)


def native_bf16(device: torch.device | str) -> bool:
    """Whether bf16 matrix work is native on ``device``."""
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type == "cpu":
        return cpu_has_native_bf16()
    return False


_said: set[tuple[str, str]] = set()


def resolve_precision(name: str | None, device: torch.device | str = "cpu") -> str:
    """``fp32`` or ``bf16`` for a requested ``fp32|bf16|auto`` (None: fp32); logged once."""
    name = name or "fp32"
    if name not in PRECISIONS:
        raise MRNetVLADError(f"precision: unknown {name!r}, expected one of {', '.join(PRECISIONS)}")
    device = torch.device(device)
    chosen = name if name != "auto" else ("bf16" if native_bf16(device) else "fp32")
    key = (name, device.type)
    if key not in _said:
        _said.add(key)
        why = " (native bf16 on this device)" if name == "auto" and chosen == "bf16" else ""
        if name == "auto" and chosen == "fp32":
            why = " (no native bf16 on this device)"
        log.info("precision: %s%s", chosen, why)
        if chosen == "bf16" and not native_bf16(device):
            # still bf16's numbers (a map built in bf16 elsewhere is queried alike), but oneDNN
            # emulates it or ATen's reference kernels run it: 7x slower than fp32 on an AVX2 CPU
            log.warning("precision bf16: this %s has no native bf16 (AMX-BF16, AVX512-BF16 or a bf16 GPU): "
                        "emulated, several times slower than fp32; --precision auto picks fp32 here",
                        device.type.upper())
    return chosen


def check_feature_precision(precision: str | None, what: str) -> None:
    """Refuse int8 where encoder features are needed (``what`` says where): the int8 graphs give
    descriptors only, and the encoder would run in fp32 without a word."""
    if precision == "int8":
        raise MRNetVLADError(f"precision: {what}; expected fp32, bf16 or auto, got int8")


def say_mixed_precision(made: str, made_in: str, used: str, used_in: str) -> None:
    """Say that descriptors described in ``made_in`` (by ``made``) meet ones in ``used_in`` (by
    ``used``): allowed, their last bits differ, so it is said rather than refused."""
    if made_in != used_in:
        log.warning("%s described in %s, %s in %s (allowed; descriptors differ slightly)", made, made_in, used, used_in)


@contextlib.contextmanager
def encoder_precision(precision: str, device: torch.device) -> Iterator[None]:
    """The autocast context the encoder runs in (a no-op for fp32)."""
    if precision == "bf16":
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16):
            yield
    else:
        yield
