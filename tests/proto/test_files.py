"""proto.files.write_atomic: the file is whole or as it was, and no temp file is left behind."""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import pytest

from proto.files import write_atomic


def test_text_and_bytes_land_whole_in_a_new_folder(tmp_path: Path) -> None:
    target = tmp_path / "run" / "summary.json"
    write_atomic(target, json.dumps({"env_steps": 210067}) + "\n")
    assert json.loads(target.read_text()) == {"env_steps": 210067}
    write_atomic(tmp_path / "run" / "policy.bin", b"\x00\x01weights")
    assert (tmp_path / "run" / "policy.bin").read_bytes() == b"\x00\x01weights"
    assert sorted(p.name for p in target.parent.iterdir()) == ["policy.bin", "summary.json"]


def test_a_write_that_fails_leaves_the_old_file_and_no_temp(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "results.json"
    target.write_text('{"old": true}\n')

    def killed(src: object, dst: object) -> None:  # the process dies between writing and replacing
        raise OSError("killed")

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(OSError, match="killed"):
        write_atomic(target, '{"new": tru')
    assert target.read_text() == '{"old": true}\n'
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]


def test_writers_on_several_threads_each_leave_a_whole_file(tmp_path: Path) -> None:
    target = tmp_path / "status.json"
    texts = [json.dumps({"writer": i, "pad": "x" * 20_000}) for i in range(8)]
    threads = [
        threading.Thread(target=lambda t=t: [write_atomic(target, t) for _ in range(20)]) for t in texts
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert target.read_text() in texts
    assert [p.name for p in tmp_path.iterdir()] == ["status.json"]
