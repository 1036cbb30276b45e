"""``benchmarks/gpu_check.sh`` runs on a CPU (``--dry-run``): the GPU check's code, every figure in its
file, the stack planned; and every bench results file names the CPU it ran on."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import benchmarks.__main__ as bench
from learner.config import cpu_flags, cpu_model

ROOT = Path(__file__).resolve().parent.parent


def test_the_gpu_check_dry_runs_on_a_cpu_and_writes_its_figures(tmp_path: Path) -> None:
    out = tmp_path / "gpu.json"
    done = subprocess.run(
        ["benchmarks/gpu_check.sh", "--dry-run", "--out", str(out)],
        cwd=ROOT,
        env={"PATH": "/usr/bin:/bin", "PY": sys.executable},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    figures = json.loads(out.read_text())
    assert figures["gpu_check.device"] == "cpu" and figures["gpu_check.dry_run"] is True
    for obs in ("vector", "bev"):
        for precision in ("fp32", "bf16"):
            assert figures[f"learner_updates_per_s.{obs}.{precision}"] > 0
    plan = figures["stack.plan"]
    assert "OBS=bev" in plan and "ACTORS=8" in plan and "DEVICE=cpu" in plan
    assert not any(key.startswith("stack.train_") for key in figures)  # planned, not run
    assert figures["machine.cpu"] == cpu_model() and figures["machine.amx"] in ("yes", "no")


def test_the_gpu_check_refuses_cuda_where_torch_sees_none(tmp_path: Path) -> None:
    done = subprocess.run(
        ["benchmarks/gpu_check.sh", "--device", "cuda", "--out", str(tmp_path / "x.json")],
        cwd=ROOT,
        env={"PATH": "/usr/bin:/bin", "PY": sys.executable, "CUDA_VISIBLE_DEVICES": ""},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 2 and "no CUDA device" in done.stderr
    assert not (tmp_path / "x.json").exists()


def test_bench_results_name_the_cpu_and_its_amx(monkeypatch, tmp_path: Path) -> None:
    suite = SimpleNamespace(run=lambda quick=False: {"x_per_s": 1.0}, TARGETS={})
    monkeypatch.setattr(bench, "SUITES", {"x": suite})
    out = tmp_path / "results.json"
    assert bench.main(["--out", str(out)]) == 0
    results = json.loads(out.read_text())
    lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    named = dict(ln.split(":", 1) for ln in lscpu.splitlines() if ":" in ln)
    named = {key.strip(): value.strip() for key, value in named.items()}
    assert results["machine.cpu"].startswith(named["Model name"])  # lscpu's name, and its generation:
    if "CPU family" in named:
        assert f"(family {named['CPU family']}, model {named['Model']})" in results["machine.cpu"]
    assert results["machine.amx"] == ("yes" if "amx_bf16" in cpu_flags() else "no")
    assert results["machine.bf16"].startswith(("native (", "emulated ("))
