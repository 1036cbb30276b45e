"""``make vlm-check`` and docs/vlm.md: every section's smoke-test line, run as written (its host pointed
at a stand-in on loopback) through the real backends, against stand-ins that answer as vLLM, Ollama
and llama.cpp's server do (``tests/editor_service/vlm_dialects.py``), and against bad ones."""

from __future__ import annotations

import os
import re
import shlex
import socket
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from urllib.parse import urlsplit

import cv2
import pytest

from services import vlm_check
from tests.editor_service.fake_vlm import FakeVlmServer, Reply, gemini_ok, openai_ok
from tests.editor_service.vlm_dialects import CHAT_PATH, llamacpp, ollama, schema_answer, vllm

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs" / "vlm.md"
SECTIONS = ("Gemini", "OpenAI", "vLLM", "Ollama", "llama.cpp")
NO_ENV_FILE = ["--env-file", "/nonexistent/.env"]
"""The project's .env (if a person made one) must not change what a test sends."""


def smoke_line(section: str) -> dict[str, str]:
    """The ``KEY=VALUE ... make vlm-check`` line of a docs/vlm.md section, as settings."""
    text = DOCS.read_text(encoding="utf-8")
    match = re.search(rf"^## {re.escape(section)}.*?(?=^## |\Z)", text, re.MULTILINE | re.DOTALL)
    assert match, f"docs/vlm.md has no section {section!r}"
    lines = [line for line in match.group(0).splitlines() if line.rstrip().endswith("make vlm-check")]
    assert len(lines) == 1, f"section {section!r} should have one smoke-test line, has {len(lines)}"
    words = shlex.split(lines[0])
    assert words[-2:] == ["make", "vlm-check"]
    return dict(word.split("=", 1) for word in words[:-2])


def pointed_at(settings: dict[str, str], url: str) -> dict[str, str]:
    """The settings with the server's scheme and host replaced by the stand-in's (the path kept)."""
    out = dict(settings)
    key = "VILTA_OPENAI_URL" if settings["BACKEND"] == "openai" else "VILTA_GEMINI_URL"
    path = urlsplit(settings.get(key, "")).path
    out[key] = url + path
    return out


OUT_NAME = "overlay.png"


@pytest.fixture
def check(monkeypatch, capsys, tmp_path) -> Callable[[dict[str, str]], tuple[int, str, str]]:
    """``check(settings)``: ``vlm_check.main`` with only ``settings`` (no VLM settings of the machine,
    no retries): the exit status, stdout and stderr. The overlay goes to ``tmp_path / OUT_NAME``."""
    for name in list(os.environ):
        if name.startswith("VILTA_") or name in {"GEMINI_API_KEY", "OPENAI_API_KEY", "CONFIG", "BACKEND"}:
            monkeypatch.delenv(name)
    for name in ("BACKEND", "VILTA_EDITOR_BACKEND"):  # main sets them: restored after the test
        monkeypatch.setenv(name, "")
        monkeypatch.delenv(name)
    monkeypatch.setenv("VILTA_VLM_RETRIES", "0")

    def run(settings: dict[str, str]) -> tuple[int, str, str]:
        for key, value in settings.items():
            monkeypatch.setenv(key, value)
        code = vlm_check.main(["--out", str(tmp_path / OUT_NAME), *NO_ENV_FILE])
        captured = capsys.readouterr()
        return code, captured.out, captured.err

    return run


def _horizon() -> int:
    return vlm_check.load_scene(vlm_check.SCENE).horizon


def _good_reply(call) -> Reply:
    """OpenAI's and Gemini's own replies (tests/editor_service/fake_vlm.py), fitted to the schema."""
    text = schema_answer({"properties": {"waypoints": {"minItems": _horizon()}}})
    return gemini_ok(text, usage=(1600, 300)) if ":generateContent" in call.path else openai_ok(text)


STAND_INS = {
    "Gemini": _good_reply,
    "OpenAI": _good_reply,
    "vLLM": vllm("Qwen/Qwen2.5-VL-7B-Instruct"),
    "Ollama": ollama(pulled=("qwen2.5vl:7b",)),
    "llama.cpp": llamacpp(mmproj=True),
}


@pytest.mark.parametrize("section", SECTIONS)
def test_each_documented_line_edits_the_recorded_scene(section, check, tmp_path) -> None:
    settings = smoke_line(section)
    with FakeVlmServer(STAND_INS[section]) as server:
        code, out, err = check(pointed_at(settings, server.url))
    assert code == 0, out + err
    assert "status    edited" in out and "vlm-check: OK" in out
    assert f"({settings['VILTA_VLM_MODEL']})" in out and "maneuver  u_turn" in out
    tokens = re.search(r"tokens    prompt (\d+), completion (\d+), total (\d+)", out)
    assert tokens and int(tokens.group(1)) > 0 and int(tokens.group(3)) > 0
    assert re.search(r"cost      \$\d\.\d{6} ", out)
    assert cv2.imread(str(tmp_path / OUT_NAME)) is not None
    call = server.calls[0]
    if section == "Gemini":
        assert call.headers["x-goog-api-key"] == settings["GEMINI_API_KEY"]
        assert call.body["generationConfig"]["responseMimeType"] == "application/json"
    else:
        assert call.path == CHAT_PATH and call.body["model"] == settings["VILTA_VLM_MODEL"]
        assert call.body["response_format"]["type"] == "json_schema"
        waypoints = call.body["response_format"]["json_schema"]["schema"]["properties"]["waypoints"]
        assert waypoints["minItems"] == waypoints["maxItems"] == _horizon()
        key = settings.get("OPENAI_API_KEY")
        assert call.headers.get("authorization") == (f"Bearer {key}" if key else None)


def test_vllm_flat_and_nested_errors_name_the_model(check, tmp_path) -> None:
    settings = smoke_line("vLLM") | {"VILTA_VLM_MODEL": "Qwen/Qwen2-VL-2B"}
    for flat in (True, False):
        with FakeVlmServer(vllm("Qwen/Qwen2.5-VL-7B-Instruct", flat_errors=flat)) as server:
            code, out, err = check(pointed_at(settings, server.url))
        assert code == 1 and "status    fallback" in out
        assert "HTTP 404" in err and "NotFoundError: The model `Qwen/Qwen2-VL-2B` does not exist." in err


def test_ollama_model_not_pulled(check, tmp_path) -> None:
    with FakeVlmServer(ollama(pulled=("llava:7b",))) as server:
        code, _, err = check(pointed_at(smoke_line("Ollama"), server.url))
    assert code == 1 and 'model "qwen2.5vl:7b" not found, try pulling it first' in err


def test_llamacpp_without_its_vision_projector(check, tmp_path) -> None:
    with FakeVlmServer(llamacpp(mmproj=False)) as server:
        code, _, err = check(pointed_at(smoke_line("llama.cpp"), server.url))
    assert code == 1 and "HTTP 500" in err and "image input is not supported" in err


def test_an_answer_that_is_not_json_fails_after_its_repair(check, tmp_path) -> None:
    with FakeVlmServer([openai_ok("Sure! The car could brake.")]) as server:
        code, out, err = check(pointed_at(smoke_line("OpenAI"), server.url))
    assert code == 1 and len(server.calls) == 2  # the answer and its one repair
    assert "status    fallback" in out and "FAILED" in err
    assert (tmp_path / OUT_NAME).is_file()  # the fallback's overlay, for a look at what happened


def test_an_unreachable_server(check, tmp_path) -> None:
    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    settings = pointed_at(smoke_line("vLLM"), f"http://127.0.0.1:{port}")
    code, _, err = check(settings)
    assert code == 1 and "connection failed" in err


def test_wrong_settings_exit_2_naming_them(check, tmp_path) -> None:
    code, _, err = check({"VILTA_EDITOR_BACKEND": "gemini"})
    assert code == 2 and "GEMINI_API_KEY" in err
    code, _, err = check({"VILTA_EDITOR_BACKEND": "gpt"})
    assert code == 2 and "VILTA_EDITOR_BACKEND" in err and "openai" in err


def test_the_env_file_names_the_backend_as_for_make_train(check, tmp_path, capsys) -> None:
    """``BACKEND`` (make train's name) in the given ``--env-file`` picks the backend checked; the
    environment wins over the file, and ``--backend`` over both."""
    env_file = tmp_path / "settings.env"
    env_file.write_text("BACKEND=gemini\n")
    out = ["--out", str(tmp_path / OUT_NAME), "--env-file", str(env_file)]
    assert vlm_check.main(out) == 2 and "GEMINI_API_KEY" in capsys.readouterr().err
    assert vlm_check.main([*out, "--backend", "scripted"]) == 0
    assert "backend   scripted" in capsys.readouterr().out
    code, stdout, _ = check({"BACKEND": "scripted"})  # the environment over a .env of the project's
    assert code == 0 and "backend   scripted" in stdout


def test_a_recorded_edit_log_is_a_scene(tmp_path) -> None:
    request = vlm_check.load_scene(vlm_check.SCENE)
    log = tmp_path / "edits.jsonl"
    log.write_text('{"request": ' + request.model_dump_json() + ', "response": {}}\n')
    assert vlm_check.load_scene(log) == request
    (tmp_path / "empty.jsonl").write_text("")
    with pytest.raises(ValueError, match="empty"):
        vlm_check.load_scene(tmp_path / "empty.jsonl")


def test_the_command_line_as_make_runs_it(tmp_path) -> None:
    """``make vlm-check`` runs ``python -m services.vlm_check``: the offline default edits the scene."""
    dry = subprocess.run(["make", "-n", "vlm-check", "OUT=x.png"], cwd=ROOT, capture_output=True, text=True)
    assert "-m services.vlm_check" in dry.stdout and "--out x.png" in dry.stdout
    env = {"PATH": "/usr/bin:/bin", "VILTA_EDITOR_BACKEND": "scripted"}
    done = subprocess.run(
        [sys.executable, "-m", "services.vlm_check", "--out", str(tmp_path / "s.png"), *NO_ENV_FILE],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "backend   scripted" in done.stdout and "tokens    -" in done.stdout
    assert cv2.imread(str(tmp_path / "s.png")) is not None
