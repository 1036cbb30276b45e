"""``make train`` refuses to start on ports another run listens on: its services would join that run."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from services import train
from services.train import busy_ports

COMPOSE = Path(__file__).resolve().parents[2] / "docker-compose.yml"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_port_someone_listens_on_is_named() -> None:
    free = _free_port()
    with socket.socket() as listener:
        listener.bind(("0.0.0.0", 0))
        listener.listen()
        taken = listener.getsockname()[1]
        environ = {"ZENOH_PORT": str(taken), "EDITOR_PORT": str(free)}
        assert busy_ports(environ) == [f"ZENOH_PORT={taken}"]
    assert busy_ports({"ZENOH_PORT": str(free), "EDITOR_PORT": str(_free_port())}) == []


def test_make_train_stops_before_launching_anything(tmp_path: Path, monkeypatch, capsys) -> None:
    with socket.socket() as listener:
        listener.bind(("0.0.0.0", 0))
        listener.listen()
        taken = listener.getsockname()[1]
        monkeypatch.setenv("ZENOH_PORT", str(_free_port()))
        monkeypatch.setenv("EDITOR_PORT", str(taken))
        monkeypatch.setenv("RUNS_DIR", str(tmp_path / "runs"))
        monkeypatch.setenv("RUN_ID", "refused")
        launched = []
        monkeypatch.setattr(train.subprocess, "call", lambda *a, **k: launched.append(a) or 0)
        assert train.main() == 2
    err = capsys.readouterr().err
    assert f"EDITOR_PORT={taken} already in use" in err and "ZENOH_PORT=27447 EDITOR_PORT=28080" in err
    assert launched == [] and not (tmp_path / "runs" / "refused").exists()


def test_a_port_that_is_not_a_number_is_named() -> None:
    with pytest.raises(ValueError, match="ZENOH_PORT='seven': a port number"):
        busy_ports({"ZENOH_PORT": "seven"})


def test_make_train_reads_the_dotenv_for_its_own_choices(tmp_path: Path, monkeypatch) -> None:
    """The run's name (CONFIG), the CPU split (PIN_CPUS) and RUNS_DIR come from the .env beside the
    compose file as the launcher's settings do; the shell still wins (TORCH_THREADS)."""
    compose = tmp_path / "docker-compose.yml"
    compose.write_text(COMPOSE.read_text())
    (tmp_path / ".env").write_text(
        f"CONFIG=cat\nPIN_CPUS=off\nRUNS_DIR={tmp_path / 'from-dotenv'}\nTORCH_THREADS=7\n"
        f"ZENOH_PORT={_free_port()}\nEDITOR_PORT={_free_port()}\n"
    )
    for var in ("CONFIG", "PIN_CPUS", "RUNS_DIR", "RUN_ID", "RESUME", "ZENOH_PORT", "EDITOR_PORT"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("COMPOSE_FILE", str(compose))
    monkeypatch.setenv("TORCH_THREADS", "1")
    launched: list[dict[str, str]] = []
    monkeypatch.setattr(train.subprocess, "call", lambda *a, env, **k: launched.append(env) or 0)
    assert train.main() == 0
    (run_dir,) = (tmp_path / "from-dotenv").iterdir()
    assert run_dir.name.startswith("cat-") and (run_dir / "logs").is_dir()
    (env,) = launched
    assert "LEARNER_CPUS" not in env and env["RUN_ID"] == run_dir.name and env["TORCH_THREADS"] == "1"


def test_a_busy_port_named_in_the_dotenv_is_refused(tmp_path: Path, monkeypatch, capsys) -> None:
    """The port check reads the environment the launcher will see, the ``.env`` included."""
    compose = tmp_path / "docker-compose.yml"
    compose.write_text(COMPOSE.read_text())
    with socket.socket() as listener:
        listener.bind(("0.0.0.0", 0))
        listener.listen()
        taken = listener.getsockname()[1]
        dotenv = f"ZENOH_PORT={taken}\nEDITOR_PORT={_free_port()}\nRUNS_DIR={tmp_path}\n"
        (tmp_path / ".env").write_text(dotenv)
        for var in ("ZENOH_PORT", "EDITOR_PORT", "RUNS_DIR", "RUN_ID"):
            monkeypatch.delenv(var, raising=False)
        monkeypatch.setenv("COMPOSE_FILE", str(compose))
        launched = []
        monkeypatch.setattr(train.subprocess, "call", lambda *a, **k: launched.append(a) or 0)
        assert train.main() == 2
    assert f"ZENOH_PORT={taken} already in use" in capsys.readouterr().err and launched == []
