"""The edit log follows the run: with no ``RUN_ID`` and no ``VILTA_EDIT_LOG``, the editor writes into
the folder of the run the learner names, on a real Zenoh router with a real learner process."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from editor_service.backends import make_backend
from editor_service.pipeline import run_edit
from editor_service.settings import EditorSettings
from editor_service.store import EditStore
from proto.edit import EditRequest
from proto.keys import alive_key, edit_key
from proto.runs import run_edit_log, run_id_of
from tests.editor_service import test_zenoh
from tests.editor_service.server import serve
from tests.editor_service.test_zenoh import _client, _editor, _editor_alive, _payload, _wait, query

ROOT = Path(__file__).resolve().parents[2]
router = test_zenoh.router
"""The Zenoh router fixture (a router session on a free loopback port)."""


def _edit_over_zenoh(session, request_id: str) -> None:
    replies = query(session, edit_key("actor-0"), json.dumps(_payload(request_id=request_id)).encode())
    assert replies.count == 1 and not replies.errors, replies.errors


def _logged_ids(path: Path) -> list[str]:
    return [json.loads(line)["request"]["request_id"] for line in path.read_text().splitlines()]


def _start_learner(port: int, runs_dir: Path) -> subprocess.Popen:
    """``python -m learner`` as the compose file starts it, but with ``RUN_ID`` unset."""
    env = {k: v for k, v in os.environ.items() if k not in {"RUN_ID", "RESUME", "CONFIG", "STEPS"}}
    env |= {
        "ZENOH_MODE": "client",
        "ZENOH_CONNECT": f"tcp/127.0.0.1:{port}",
        "RUNS_DIR": str(runs_dir),
        "DEVICE": "cpu",
        "TORCH_THREADS": "1",
        "BUFFER_SIZE": "1000",
        "PROGRESS": "0",
        "PIN_CPUS": "off",
    }
    return subprocess.Popen(
        [sys.executable, "-m", "learner"],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_the_edit_log_lands_in_the_learners_run_folder(router: int, tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    settings = {"RUNS_DIR": runs}
    assert EditorSettings(**settings).follows_run  # no RUN_ID, no VILTA_EDIT_LOG, Zenoh on
    with serve(_editor(router, "run-editor", **settings)):
        session = _client(router)
        learner = None
        try:
            _wait(lambda: _editor_alive(session, "run-editor"), "the editor's liveliness token")
            _edit_over_zenoh(session, "before-the-learner")
            assert not runs.exists() or not list(runs.rglob("edits.jsonl"))  # held, not in runs/local
            learner = _start_learner(router, runs)
            _wait(lambda: list(runs.glob("*/config.json")), "the learner's run folder", timeout_s=240)
            run_dir = next(runs.glob("*/config.json")).parent
            assert json.loads((run_dir / "config.json").read_text())["run_id"] == run_dir.name
            log = run_edit_log(runs, run_dir.name)
            _wait(log.is_file, "the held edit in the learner's run folder", timeout_s=60)
            _edit_over_zenoh(session, "with-the-learner")
            _wait(lambda: len(_logged_ids(log)) == 2, "the second edit in the log")
            assert _logged_ids(log) == ["before-the-learner", "with-the-learner"]
            assert [p.parent.name for p in runs.rglob("edits.jsonl")] == [run_dir.name]
        finally:
            session.close()
            if learner is not None:
                learner.send_signal(signal.SIGTERM)
                try:
                    learner.wait(timeout=120)
                except subprocess.TimeoutExpired:
                    learner.kill()
                    learner.wait()


def test_a_named_run_or_log_is_not_followed(tmp_path: Path) -> None:
    named = EditorSettings(RUN_ID="exp-a-s0", RUNS_DIR=tmp_path)
    assert named.fixed_edit_log == tmp_path / "exp-a-s0" / "edits.jsonl" and not named.follows_run
    explicit = EditorSettings(VILTA_EDIT_LOG=tmp_path / "x.jsonl", RUN_ID="exp-a-s0")
    assert explicit.fixed_edit_log == tmp_path / "x.jsonl"
    assert not EditorSettings(VILTA_ZENOH=False).follows_run  # REST only: no learner to follow
    with pytest.raises(ValueError, match="one folder name"):
        EditorSettings(RUN_ID="../elsewhere")


@pytest.mark.parametrize(
    ("key", "run_id"),
    [
        (alive_key("learner", "20261221-120000-vector"), "20261221-120000-vector"),
        (alive_key("learner", "exp-comparison-sac-s0"), "exp-comparison-sac-s0"),
        (alive_key("learner", ".."), None),
        (alive_key("actor", "0"), None),
        (alive_key("learner", "a b"), None),
    ],
)
def test_the_run_id_a_learner_token_announces(key: str, run_id: str | None) -> None:
    assert run_id_of(key) == run_id


def test_held_edits_are_written_first_and_bounded(tmp_path: Path) -> None:
    store = EditStore(keep=2, hold=True)
    backend = make_backend("scripted")
    for i in range(3):
        request = EditRequest.model_validate(_payload(request_id=f"r{i}"))
        store.add(request, asyncio.run(run_edit(request, backend)))
    log = tmp_path / "run" / "edits.jsonl"
    store.log_to(log)
    assert _logged_ids(log) == ["r1", "r2"]  # the oldest held edit beyond keep is dropped
    request = EditRequest.model_validate(_payload(request_id="r3"))
    store.add(request, asyncio.run(run_edit(request, backend)))
    assert _logged_ids(log) == ["r1", "r2", "r3"]
