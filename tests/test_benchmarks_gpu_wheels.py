"""The GPU machine gets every runtime dependency: its image holds most (benchmarks/gpu_image_packages.txt),
and benchmarks/gpu_wheels.txt names the rest, pinned as this environment has them, for
benchmarks/gpu_wheels.sh to download and benchmarks/gpu_check.sh to install there."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
DEVICE_PYTHON = "3.12"
"""The image's python3 (benchmarks/gpu_image_packages.txt): markers are read for it."""


def listed(name: str) -> list[str]:
    lines = (ROOT / "benchmarks" / name).read_text().splitlines()
    return [line.strip() for line in lines if line.strip() and not line.startswith("#")]


def wheels() -> dict[str, str]:
    """gpu_wheels.txt as {name: version}."""
    pins = [Requirement(line) for line in listed("gpu_wheels.txt")]
    return {canonicalize_name(r.name): str(r.specifier).removeprefix("==") for r in pins}


def image() -> set[str]:
    return {canonicalize_name(name) for name in listed("gpu_image_packages.txt")}


def runtime_closure() -> set[str]:
    """Every distribution pyproject's runtime dependencies need, transitively, in this environment;
    below a package the image holds (torch, its own CUDA build, among them) the image's own needs."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    todo = [Requirement(d) for d in project["dependencies"]]
    seen: set[str] = set()
    while todo:
        name = canonicalize_name(todo.pop().name)
        if name in seen:
            continue
        seen.add(name)
        if name in image():
            continue
        for spec in metadata.requires(name) or []:
            req = Requirement(spec)
            if req.marker is None or req.marker.evaluate({"extra": "", "python_version": DEVICE_PYTHON}):
                todo.append(req)
    return seen


def test_the_image_and_the_wheels_hold_every_runtime_dependency() -> None:
    carried = wheels()
    missing = sorted(runtime_closure() - image() - set(carried))
    assert missing == [], f"neither in the GPU image nor in benchmarks/gpu_wheels.txt: {missing}"
    assert sorted(image() & set(carried)) == []  # carry one only for another version: none needs that
    assert sorted(set(carried) - runtime_closure()) == []  # nothing carried that nothing needs


def test_the_wheels_are_pinned_as_this_environment_has_them() -> None:
    for name, version in wheels().items():
        assert version == metadata.version(name), name


def test_without_a_venv_the_check_installs_the_wheels_and_runs_on_python3(tmp_path: Path) -> None:
    """gpu_check.sh as on the GPU machine: no .venv, a .whl/ folder, a python3 on the PATH. A copy of
    the script beside a probe in place of benchmarks.gpu_check, and a wheel built here for the probe
    to import: it must run on python3, with the wheel installed where GPU_SITE says."""
    repo = tmp_path / "repo"
    (repo / "benchmarks").mkdir(parents=True)
    shutil.copy(ROOT / "benchmarks" / "gpu_check.sh", repo / "benchmarks")
    (repo / "benchmarks" / "__init__.py").write_text("")
    (repo / "benchmarks" / "gpu_check.py").write_text(
        "import sys\nimport vilta_probe\nprint('probe', vilta_probe.__file__, sys.argv[1:])\n"
    )
    source = tmp_path / "probe"
    source.mkdir()
    (source / "vilta_probe.py").write_text("")
    (source / "pyproject.toml").write_text(
        '[build-system]\nrequires = ["setuptools"]\nbuild-backend = "setuptools.build_meta"\n'
        '[project]\nname = "vilta-probe"\nversion = "1.0"\n[tool.setuptools]\npy-modules = ["vilta_probe"]\n'
    )
    pip_wheel = [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation"]
    built = subprocess.run(
        [*pip_wheel, "-w", str(repo / ".whl"), str(source)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert built.returncode == 0, built.stderr[-2000:]
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "python3").write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
    (bin_dir / "python3").chmod(0o755)
    site = tmp_path / "site"
    done = subprocess.run(
        ["bash", str(repo / "benchmarks" / "gpu_check.sh"), "--dry-run"],
        env={
            "PATH": f"{bin_dir}:/usr/bin:/bin",
            "PY": str(repo / ".venv" / "bin" / "python"),
            "GPU_SITE": str(site),
        },
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == f"probe {site / 'vilta_probe.py'} ['--dry-run']"
