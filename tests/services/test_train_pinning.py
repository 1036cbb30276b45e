"""``make train``'s CPU split (services.train.pinning_env): what it hands the compose file's cpuset."""

from __future__ import annotations

import pytest

from proto.cpus import cpu_split, learner_threads, usable_cpus
from services import train


def no_gpu(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(train, "cuda_learner", lambda environ: False)


def test_auto_gives_the_learner_its_threads_cores_and_the_rest_to_the_others(monkeypatch) -> None:
    no_gpu(monkeypatch)
    monkeypatch.setattr(train, "usable_cpus", lambda: [0, 1, 2, 3])
    monkeypatch.setattr("os.cpu_count", lambda: 4)  # TORCH_THREADS=0: half the cores
    assert train.pinning_env({}) == {"LEARNER_CPUS": "0-1", "WORKER_CPUS": "2-3"}
    assert train.pinning_env({"TORCH_THREADS": "2"}) == {"LEARNER_CPUS": "0-1", "WORKER_CPUS": "2-3"}
    assert train.pinning_env({"PIN_CPUS": "auto", "TORCH_THREADS": "3"}) == {
        "LEARNER_CPUS": "0-2",
        "WORKER_CPUS": "3",
    }


def test_this_machine_default(monkeypatch) -> None:
    no_gpu(monkeypatch)
    split = cpu_split(learner_threads(), usable_cpus())
    expected = {} if split is None else {"LEARNER_CPUS": split[0], "WORKER_CPUS": split[1]}
    assert train.pinning_env({}) == expected


@pytest.mark.parametrize(
    "environ",
    [
        {"PIN_CPUS": "off"},
        {"PIN_CPUS": "OFF", "TORCH_THREADS": "1"},
        {"LEARNER_CPUS": "1"},  # given by hand: left as given
        {"WORKER_CPUS": "0"},
        {"TORCH_THREADS": "4"},  # no core left for the others
    ],
)
def test_no_split_when_off_given_or_impossible(monkeypatch, environ: dict[str, str]) -> None:
    no_gpu(monkeypatch)
    monkeypatch.setattr(train, "usable_cpus", lambda: [0, 1, 2, 3])
    assert train.pinning_env(environ) == {}


def test_a_cuda_learner_is_not_pinned(monkeypatch) -> None:
    monkeypatch.setattr(train, "usable_cpus", lambda: [0, 1, 2, 3])
    assert train.pinning_env({"DEVICE": "cuda", "TORCH_THREADS": "1"}) == {}
    assert train.pinning_env({"DEVICE": "cuda:1", "TORCH_THREADS": "1"}) == {}
    assert train.pinning_env({"DEVICE": "cpu", "TORCH_THREADS": "1"}) == {
        "LEARNER_CPUS": "0",
        "WORKER_CPUS": "1-3",
    }


@pytest.mark.parametrize(
    ("environ", "message"),
    [
        ({"PIN_CPUS": "yes"}, r"PIN_CPUS='yes': allowed values are auto, off"),
        ({"TORCH_THREADS": "two"}, r"TORCH_THREADS='two': a whole number of threads"),
    ],
)
def test_bad_values_name_what_is_allowed(monkeypatch, environ: dict[str, str], message: str) -> None:
    no_gpu(monkeypatch)
    with pytest.raises(ValueError, match=message):
        train.pinning_env(environ)


def test_make_train_refuses_a_bad_value_before_starting_anything(monkeypatch, tmp_path, capsys) -> None:
    monkeypatch.setenv("PIN_CPUS", "sometimes")
    monkeypatch.setenv("RUNS_DIR", str(tmp_path))
    assert train.main() == 2
    assert "PIN_CPUS='sometimes': allowed values are auto, off" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
