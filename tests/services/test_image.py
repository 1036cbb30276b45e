"""The Dockerfile, offline: its runtime image installs pyproject's runtime dependencies and no extra, no
dev or test tool reaches it through them, and its build imports every compose service's module.

No Docker engine runs here (``make compose-test`` builds and runs the image).
"""

from __future__ import annotations

import importlib.metadata
import re
import tomllib
from pathlib import Path

import pytest
import yaml
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parents[2]
DOCKERFILE = REPO / "Dockerfile"
COMPOSE = REPO / "docker-compose.yml"
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
# Tools that only tests and development use: none may be installed in the image.
DEV_ONLY = ("pytest", "ruff", "hypothesis", "schemathesis", "check-jsonschema", "metadrive-simulator")


def instructions(dockerfile: str) -> list[tuple[str, str]]:
    """The Dockerfile's instructions as (keyword, arguments), continuation lines joined, comments dropped."""
    joined = re.sub(
        r"\\\n", "", "\n".join(line for line in dockerfile.splitlines() if not line.lstrip().startswith("#"))
    )
    result = []
    for line in joined.splitlines():
        if line.strip():
            keyword, _, arguments = line.strip().partition(" ")
            result.append((keyword.upper(), arguments.strip()))
    return result


def install_problems(dockerfile: str) -> list[str]:
    """What in the Dockerfile installs more than pyproject's runtime dependencies: an extra, the project
    itself with extras, or a package of an optional-dependencies group named on a pip command line."""
    extras = {
        canonicalize_name(Requirement(spec).name)
        for group in PYPROJECT["project"]["optional-dependencies"].values()
        for spec in group
    }
    problems = []
    for keyword, arguments in instructions(dockerfile):
        if keyword != "RUN" or "pip install" not in arguments:
            continue
        if re.search(r"\.\[[^\]]*\]", arguments):
            problems.append(f"installs the project with extras: {arguments}")
        if "optional-dependencies" in arguments:
            problems.append(f"reads an optional-dependencies group: {arguments}")
        words = {canonicalize_name(re.split(r"[=<>!~\[]", word)[0]) for word in arguments.split()}
        problems.extend(f"installs {name}, an optional dependency" for name in sorted(words & extras))
    return problems


def imported_at_build(dockerfile: str) -> set[str]:
    """The modules that the runtime stage's `python -c "import ..."` check imports."""
    runtime = dockerfile.rsplit("\nFROM ", 1)[1]
    modules: set[str] = set()
    for keyword, arguments in instructions(runtime):
        for statement in re.findall(r'python -c "import ([^"]+)"', arguments) if keyword == "RUN" else []:
            modules.update(name.strip() for name in statement.split(","))
    return modules


def runtime_closure() -> set[str]:
    """Every distribution that pyproject's runtime dependencies pull in, as installed here (no extras)."""
    seen: set[str] = set()
    pending = [Requirement(spec) for spec in PYPROJECT["project"]["dependencies"]]
    while pending:
        requirement = pending.pop()
        name = canonicalize_name(requirement.name)
        if name in seen or (
            requirement.marker is not None and not requirement.marker.evaluate({"extra": ""})
        ):
            continue
        seen.add(name)
        pending.extend(Requirement(spec) for spec in importlib.metadata.requires(name) or [])
    return seen


def test_the_image_installs_only_the_runtime_dependencies() -> None:
    text = DOCKERFILE.read_text()
    assert install_problems(text) == []
    # ... and it does install them: the requirements come from pyproject's `dependencies`.
    assert "['project']['dependencies']" in text


@pytest.mark.parametrize(
    "bad_step",
    [
        "RUN pip install -e '.[dev]'",
        "RUN /opt/vilta/bin/pip install pytest==9.2.0",
        "RUN pip install \\\n    scenariogeneration",
    ],
)
def test_the_check_catches_a_dev_install(bad_step: str) -> None:
    assert install_problems(DOCKERFILE.read_text() + "\n" + bad_step + "\n")


def test_no_dev_tool_comes_with_the_runtime_dependencies() -> None:
    closure = runtime_closure()
    assert "torch" in closure and "fastapi" in closure  # the closure is read from the installed metadata
    assert sorted(closure & {canonicalize_name(name) for name in DEV_ONLY}) == []


def test_the_build_imports_every_services_module() -> None:
    imported = imported_at_build(DOCKERFILE.read_text())
    for name, service in yaml.safe_load(COMPOSE.read_text())["services"].items():
        command = service["command"]
        module = command[command.index("-m") + 1]
        is_package = (REPO / module.replace(".", "/") / "__main__.py").is_file()
        assert (f"{module}.__main__" if is_package else module) in imported, (name, module)
