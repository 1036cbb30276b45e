"""What a bench row was measured on: the CPU's model name (``lscpu``), AMX, bf16 arithmetic.

Ratios are compared only within one machine, so every results file names it::

    machine_rows()  # {"machine.cpu": "AMD EPYC", "machine.amx": "no", "machine.bf16": "native (...)"}
"""

from __future__ import annotations

import subprocess
from pathlib import Path

from learner.config import cpu_flags, native_bf16_feature


def cpu_model() -> str:
    """``lscpu``'s "Model name" (``/proc/cpuinfo``'s "model name" where there is no lscpu)."""
    try:
        text = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10, check=False).stdout
    except (OSError, subprocess.SubprocessError):
        text = ""
    for line in text.splitlines():
        if line.strip().startswith("Model name:"):
            return line.partition(":")[2].strip()
    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "unknown"
    line = next((ln for ln in cpuinfo.splitlines() if ln.startswith("model name")), "")
    return line.partition(":")[2].strip() or "unknown"


def bf16_arithmetic() -> str:
    """``native (<feature>)`` or ``emulated (no amx_bf16, no avx512_bf16)``: how a CPU learner's
    bf16 rows ran (``learner.config.BF16_CPU_FEATURES``)."""
    feature = native_bf16_feature()
    return f"native ({feature})" if feature else "emulated (no amx_bf16, no avx512_bf16)"


def machine_rows() -> dict[str, str]:
    return {
        "machine.cpu": cpu_model(),
        "machine.amx": "yes" if "amx_bf16" in cpu_flags() else "no",
        "machine.bf16": bf16_arithmetic(),
    }
