"""Numeric precision: bf16 where the hardware makes it pay, fp32 elsewhere.

- Training: bf16 autocast on GPUs and on CPUs with AMX (``select_precision``).
- Inference: ``inference_model`` gives a copy of the model with its network
  weights converted to bf16 ONCE, on AMX CPUs and GPUs; autocast would re-cast
  every weight on every call and is slower than fp32 at planner batch sizes.
  Elsewhere the fp32 model is used unchanged (bf16 is emulated and slow on CPUs
  with neither AMX nor AVX512-BF16; with AVX512-BF16 alone, bf16 weights measured
  0.35-0.45x the naive loop against 0.86-1.01x for fp32 with the paper preset,
  scripts/bench_planner.py).  The navigation evaluation and the Drake loop plan
  with the checkpoint's fp32 weights on every CPU, so their figures do not
  depend on the CPU's bf16 support.  scripts/bench_world_model.py measures both
  precisions and the deviation from fp32.
"""

from __future__ import annotations

import copy
import functools

import torch

from sono_drake.errors import SonoDrakeError


class PrecisionError(SonoDrakeError, ValueError):
    """An unknown precision setting (one line)."""


@functools.cache
def _cpu_flags() -> frozenset[str]:
    """The CPU's feature flags from /proc/cpuinfo (empty where it cannot be read)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def cpu_has_amx() -> bool:
    """True when this CPU has AMX tiles with bf16 (detected at run time)."""
    probe = getattr(torch.cpu, "_is_amx_tile_supported", None)
    if probe is not None:
        try:
            return bool(probe())
        except RuntimeError:
            pass
    return "amx_bf16" in _cpu_flags()


def bf16_support() -> str:
    """One phrase for the benchmarks: how this CPU multiplies bf16.  AVX512-BF16
    without AMX (e.g. AMD Zen 4 / 5, Intel Cooper Lake) has native bf16 dot
    products; the inference rule below still keys on AMX."""
    if cpu_has_amx():
        return "AMX bf16 tiles"
    if "avx512_bf16" in _cpu_flags():
        return "AVX512-BF16 without AMX (native bf16 dot products: compare the rows)"
    return "no AMX, no AVX512-BF16 (bf16 is emulated: expect it slower than fp32)"


def select_precision(device: torch.device, requested: str = "auto") -> tuple[str, str]:
    """("bf16" | "fp32", one line saying why)."""
    if requested not in ("auto", "bf16", "fp32"):
        raise PrecisionError(f"--precision must be auto, bf16 or fp32: {requested!r}")
    if requested == "fp32":
        return "fp32", "precision: fp32 (requested)"
    if device.type == "cuda":
        if torch.cuda.is_bf16_supported():
            return "bf16", "precision: bf16 autocast (GPU)"
        return "fp32", "precision: fp32 (GPU without bf16)"
    if cpu_has_amx():
        return "bf16", "precision: bf16 autocast (CPU with AMX)"
    if requested == "bf16":
        return "bf16", "precision: bf16 autocast (requested; this CPU has no AMX)"
    return "fp32", "precision: fp32 (CPU without AMX)"


def inference_model(model, device: torch.device | str = "cpu"):
    """(model for inference, one line): bf16 weights on AMX CPUs / GPUs, else fp32.

    The given model is left unchanged (a bf16 copy is returned when used).
    """
    device = torch.device(device)
    use_bf16 = (device.type == "cuda" and torch.cuda.is_bf16_supported()) or (
        device.type == "cpu" and cpu_has_amx()
    )
    if not use_bf16:
        return model, "inference: fp32 weights (no AMX / bf16 support)"
    fast = copy.deepcopy(model).eval().cast_weights_(torch.bfloat16)
    where = "GPU" if device.type == "cuda" else "CPU with AMX"
    return fast, f"inference: bf16 weights ({where})"
