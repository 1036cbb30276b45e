"""What a bench row was measured on: the CPU's model (``learner.config.cpu_model``), AMX, bf16 arithmetic.

Ratios are compared only within one machine, so every results file names it::

    machine_rows()  # {"machine.cpu": "AMD EPYC (family 26, model 2)", "machine.amx": "no",
                    #  "machine.bf16": "native (avx512_bf16)"}
"""

from __future__ import annotations

from learner.config import cpu_flags, cpu_model, native_bf16_feature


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
