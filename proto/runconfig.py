"""Named run configurations, ``configs/<name>.yaml``, read by every process of a run.

One file names a baseline or ablation for the whole topology; each room takes its own section::

    description: VILTA with the scripted editor, one challenging episode per 8 normal ones
    env:        {adversary: ..., reward: ...}   # TownEnv config overrides (actors and evaluation)
    scheduler:  {ratio: 8, maps: [town-a]}
    editor:     {backend: scripted}
    learner:    {lr: 1.0e-4}                     # LearnerSettings field overrides

Environment variables set explicitly (``make train RATIO=4``) win over the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field
from pydantic_settings import BaseSettings

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


class RunConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = "default"
    description: str = ""
    env: dict[str, Any] = Field(default_factory=dict)
    """Overrides of ``TownEnv.default_config()`` (the env validates them)."""
    scheduler: dict[str, Any] = Field(default_factory=dict)
    editor: dict[str, Any] = Field(default_factory=dict)
    learner: dict[str, Any] = Field(default_factory=dict)


def available_configs(directory: Path = CONFIG_DIR) -> list[str]:
    return sorted(p.stem for p in directory.glob("*.yaml"))


def load_run_config(name: str | None, directory: Path = CONFIG_DIR) -> RunConfig:
    """The named configuration (a name in ``configs/`` or a path to a YAML file); empty -> defaults."""
    if not name:
        return RunConfig()
    path = Path(name)
    if path.suffix not in (".yaml", ".yml"):
        path = directory / f"{name}.yaml"
    if not path.is_file():
        known = ", ".join(available_configs(directory)) or "none"
        raise ValueError(f"no run configuration {name!r} (looked for {path}); known: {known}")
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path} must hold a mapping with sections env/scheduler/editor/learner")
    data.setdefault("name", path.stem)
    try:
        return RunConfig.model_validate(data)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from err


def apply_section(settings: BaseSettings, section: dict[str, Any], where: str) -> BaseSettings:
    """``settings`` with a config file's section filling every field the environment left unset.

    A variable set explicitly (``make train RATIO=4``) wins over the file; an unknown key in the
    file is an error that names the allowed ones.
    """
    cls = type(settings)
    unknown = sorted(set(section) - set(cls.model_fields))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(cls.model_fields)}")
    from_file = {k: v for k, v in section.items() if k not in settings.model_fields_set}
    if not from_file:
        return settings
    explicit = {k: getattr(settings, k) for k in settings.model_fields_set}
    return cls(**(from_file | explicit))


S = TypeVar("S", bound=BaseSettings)


def load_with_config(cls: type[S], section: str) -> S:
    """``cls()`` from the environment, over its named configuration's (``CONFIG``) ``section``
    (``editor``, ``scheduler``, ...), over the defaults: a service's settings as it starts."""
    base = cls()
    config = getattr(base, "config", "")
    run = load_run_config(config)
    return apply_section(base, getattr(run, section), f"config {config!r} {section}")  # type: ignore[return-value]
