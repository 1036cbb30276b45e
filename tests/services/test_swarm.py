"""``python -m services.up.swarm``: the project's compose files rendered as a Swarm stack file (what
``docker stack deploy`` reads; ``make compose-test`` deploys it on a real single-node swarm)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from services.up.compose import ComposeError
from services.up.swarm import DROPPED, STACK_VERSION, main, merge, render

ROOT = Path(__file__).resolve().parents[2]
FILES = [ROOT / "docker-compose.yml", ROOT / "docker-compose.swarm.yml"]


def test_the_stack_file_has_every_service_and_nothing_swarm_refuses() -> None:
    stack = render(FILES, {"ACTORS": "3", "STEPS": "5000", "UID": "1000"})
    assert stack["version"] == STACK_VERSION and "name" not in stack
    assert set(stack["services"]) == {"router", "editor", "scheduler", "learner", "actor"}
    for name, service in stack["services"].items():
        assert not set(DROPPED) & set(service), name
        assert service["deploy"]["restart_policy"]["condition"] in ("on-failure", "none"), name
        assert all(isinstance(v, str) for v in service.get("environment", {}).values()), name
    actor, learner = stack["services"]["actor"], stack["services"]["learner"]
    assert actor["deploy"]["replicas"] == 3  # a number, not the string interpolation gives
    assert actor["stop_grace_period"] == "60s"
    assert learner["deploy"]["placement"]["constraints"] == ["node.role == manager"]
    assert learner["environment"]["STEPS"] == "5000"  # a bare key takes this environment's value
    assert "RESUME" not in learner["environment"]  # a bare key unset here is left out
    assert learner["environment"]["VILTA_UID"] == "1000"
    runs = next(v for v in learner["volumes"] if v.endswith(":/app/runs"))
    assert Path(runs.split(":")[0]).is_absolute() and runs.startswith(str(ROOT))


def test_restart_policies_map_and_bad_values_are_named() -> None:
    stack = render(FILES, {})
    assert stack["services"]["learner"]["deploy"]["restart_policy"]["condition"] == "none"
    assert stack["services"]["actor"]["deploy"]["restart_policy"]["condition"] == "on-failure"
    with pytest.raises(ComposeError, match=r"deploy\.replicas 'many' is not a whole number"):
        render(FILES, {"ACTORS": "many"})


def test_overlays_merge_mappings_and_replace_the_rest() -> None:
    assert merge({"a": {"b": 1, "c": [1]}, "d": 1}, {"a": {"c": [2], "e": 3}}) == {
        "a": {"b": 1, "c": [2], "e": 3},
        "d": 1,
    }


def test_the_command_line_writes_yaml_and_refuses_a_missing_file(tmp_path: Path, capsys) -> None:
    out = tmp_path / "stack.yml"
    assert main(["-f", str(FILES[0]), "-f", str(FILES[1]), "-o", str(out)]) == 0
    router = yaml.safe_load(out.read_text())["services"]["router"]
    assert router["ports"] == [{"target": 7447, "published": 7447, "mode": "host"}]
    assert router["deploy"]["endpoint_mode"] == "dnsrr"
    assert main(["-f", str(tmp_path / "nope.yml")]) == 2
    assert "compose file not found" in capsys.readouterr().err
