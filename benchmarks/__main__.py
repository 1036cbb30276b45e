"""``python -m benchmarks [--quick]``: run every suite, write bench/results.json, print a table."""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import traceback
from pathlib import Path

import torch

from benchmarks import PartlyMeasured, adversary, editor, evaluate, learner, scene, train, world
from benchmarks.machine import machine_rows
from services.analyze import meets

SUITES = {
    "world": world,
    "scene": scene,
    "adversary": adversary,
    "editor": editor,
    "learner": learner,
    "train": train,
    "evaluate": evaluate,
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run)")
    parser.add_argument("--out", default="bench/results.json")
    parser.add_argument("--only", choices=sorted(SUITES), action="append")
    args = parser.parse_args(argv)
    results: dict[str, float | int | str] = {
        "machine.cores": os.cpu_count() or 0,
        "machine.torch_threads": torch.get_num_threads(),
        "machine.python": platform.python_version(),
        "machine.torch": torch.__version__,
        **machine_rows(),  # the CPU model, AMX yes / no, bf16 native or emulated
    }
    targets: dict[str, tuple[str, float]] = {}
    errors: list[str] = []
    for name in args.only or SUITES:
        print(f"running {name} ...", file=sys.stderr, flush=True)
        try:
            results.update(SUITES[name].run(quick=args.quick))
        except Exception as error:  # one broken suite must not cost the others' figures
            traceback.print_exc()
            if isinstance(error, PartlyMeasured):  # nor its own, measured before it broke
                results.update(error.figures)
            results[f"{name}.error"] = (
                f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}"
            )
            errors.append(name)
        targets.update(SUITES[name].TARGETS)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    width = max(len(k) for k in results)
    print(f"{'figure':<{width}}  {'value':>12}  target")
    failed = 0
    for key in sorted(results):
        value = results[key]
        shown = f"{value:12.3f}" if isinstance(value, float) else f"{value!s:>12}"
        target = ""
        if key in targets:
            op, bound = targets[key]
            ok = meets(value, targets[key])
            failed += not ok
            target = f"{op} {bound:g}  {'ok' if ok else 'MISSED'}"
        print(f"{key:<{width}}  {shown}  {target}")
    print(f"wrote {out}")
    if errors:
        print(f"suites that failed (see their tracebacks above): {', '.join(errors)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
