"""Serial mode: the whole topology in one process on the in-memory bus, the same code paths."""

from __future__ import annotations

import json
from pathlib import Path

from services.serial import train_serial


def test_serial_training_runs_every_part_and_loses_nothing(tmp_path: Path) -> None:
    summary = train_serial(
        actors=2,
        actor_overrides={"chunk_steps": 32},
        learner_overrides={
            "steps": 500,
            "learning_starts": 200,
            "runs_dir": str(tmp_path),
            "run_id": "serial",
            "progress": False,
            "torch_threads": 1,
        },
        scheduler_overrides={"ratio": 1},
        backend="scripted",
    )
    assert summary["env_steps"] >= 500 and summary["updates"] >= 64
    assert summary["lost_chunks"] == 0 and summary["streams"] == 2
    assert summary["acted_version_max"] >= 1
    run = tmp_path / "serial"
    assert (run / "policy.bin").is_file() and (run / "checkpoints" / "latest.pt").is_file()
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows and rows[-1]["env_steps"] == summary["env_steps"]
    schedule = summary["schedule"]
    assert schedule["ratio"] == 1 and schedule["challenging"] == schedule["issued"] // 2


def test_actors_take_the_architecture_from_the_weights_header(tmp_path: Path) -> None:
    """A learner with non-default hidden sizes: the actors rebuild their policy from the weights
    header and act with it (before, they dropped every version and acted at random all run)."""
    from proto.policy import decode_weights

    summary = train_serial(
        actors=1,
        actor_overrides={"chunk_steps": 32},
        learner_overrides={
            "steps": 400,
            "learning_starts": 150,
            "hidden": (32, 16),
            "runs_dir": str(tmp_path),
            "run_id": "hidden",
            "progress": False,
            "torch_threads": 1,
        },
        scheduler_overrides={"ratio": 0},
        backend="scripted",
    )
    header, _ = decode_weights((tmp_path / "hidden" / "policy.bin").read_bytes())
    assert header.spec.hidden == (32, 16)
    assert summary["updates"] >= 64 and summary["acted_version_max"] >= 1


def test_an_edit_source_closed_by_several_threads_at_once_closes_once() -> None:
    """Actors that share one source each close it as they end, each from its own thread (the
    two-actor scheduler test did; asyncio's ``close`` is not safe against itself)."""
    import threading

    from editor_service.backends import make_backend
    from services.serial import LocalEditSource

    backend = make_backend("scripted")
    for _ in range(50):
        source = LocalEditSource(backend)
        start, errors = threading.Barrier(4), []

        def close_it(
            source: LocalEditSource = source, start: threading.Barrier = start, errors: list[str] = errors
        ) -> None:
            start.wait()
            try:
                source.close()
            except Exception as err:  # the test reports whatever a close raised
                errors.append(repr(err))

        closers = [threading.Thread(target=close_it) for _ in range(4)]
        for closer in closers:
            closer.start()
        for closer in closers:
            closer.join(timeout=10)
        assert errors == [] and source._loop.is_closed()
        source.close()  # and once more, from this thread
