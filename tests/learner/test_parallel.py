"""The update on two threads (``PARALLEL_UPDATE=on``) is the single-threaded update, bit for bit;
both Q heads in one batched product give the per-head update to fp32 rounding; a CPU without native
bf16 is named at start when PRECISION=bf16."""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import pytest
import torch

import learner.config
from learner.core import Learner
from learner.manual_grad import ONEDNN_FP32
from learner.parallel import HelperProbe, InlineHelper, Task, UpdateHelper
from proto.chunks import TransitionChunk
from tests.learner.conftest import small_settings, spec_for


def _learner(chunks: list[TransitionChunk], fuse_heads: bool = False, **overrides: object) -> Learner:
    """A learner over ``chunks``; ``fuse_heads``: its hand-written update's layout (per head by default,
    the layout the helper thread shares)."""
    settings = small_settings(**({"learning_starts": 0, "seed": 3} | overrides))
    learner = Learner(settings, spec_for(settings), device=torch.device("cpu"))
    if learner.manual is not None:
        learner.manual.fuse_heads = fuse_heads
    for chunk in chunks:
        learner.ingest(chunk)
    return learner


def _trained(
    chunks: list[TransitionChunk], updates: int, **overrides: object
) -> tuple[Learner, torch.Tensor]:
    learner = _learner(chunks, **overrides)
    return learner, torch.stack(learner.updates(updates))


@pytest.mark.parametrize(
    ("obs", "precision", "updates", "sizes"),
    [
        ("vector", "fp32", 50, {"hidden": (500, 300), "batch_size": 256}),  # the paper's sizes
        ("vector", "bf16", 50, {"hidden": (500, 300), "batch_size": 256}),
        ("bev", "fp32", 6, {}),  # autograd; only the next batch is the helper's
    ],
)
def test_the_parallel_update_equals_the_single_threaded_one(
    vector_chunks: list[TransitionChunk],
    bev_chunks: list[TransitionChunk],
    obs: str,
    precision: str,
    updates: int,
    sizes: dict[str, object],
) -> None:
    chunks = vector_chunks if obs == "vector" else bev_chunks
    common = {"obs": obs, "precision": precision, **sizes}
    serial, serial_stats = _trained(chunks, updates, parallel_update="off", **common)
    parallel, parallel_stats = _trained(chunks, updates, parallel_update="on", **common)
    assert isinstance(serial.helper, InlineHelper)
    assert isinstance(parallel.helper, UpdateHelper)
    assert parallel.helper.ran > 0  # the second thread did take part
    assert torch.equal(serial_stats, parallel_stats)  # every update's losses, alpha, entropy
    serial_state, parallel_state = serial.loss.state_dict(), parallel.loss.state_dict()
    assert serial_state.keys() == parallel_state.keys()
    for key, value in serial_state.items():  # weights, target critic, log alpha
        assert torch.equal(value, parallel_state[key]), key
    for a, b in zip(serial.optimizer.param_groups, parallel.optimizer.param_groups, strict=True):
        for p, q in zip(a["params"], b["params"], strict=True):  # Adam's second moments too
            moments = serial.optimizer.state[p]["exp_avg_sq"], parallel.optimizer.state[q]["exp_avg_sq"]
            assert torch.equal(*moments)
    # and the serial code path is not trivially the parallel one: a different seed differs
    _, other_stats = _trained(chunks, 2, parallel_update="on", **(common | {"seed": 4}))
    assert not torch.equal(other_stats, parallel_stats[:2])


@pytest.mark.parametrize(("precision", "rtol"), [("fp32", 1e-5), ("bf16", 2e-2)])
def test_both_heads_in_one_product_give_the_per_head_update_to_rounding(
    vector_chunks: list[TransitionChunk], precision: str, rtol: float
) -> None:
    sizes = {"precision": precision, "hidden": (500, 300), "batch_size": 256}
    inline = Learner(small_settings(parallel_update="off", **sizes), spec_for(small_settings()))
    assert inline.manual is not None and inline.manual.fused() == (not ONEDNN_FP32 or precision == "bf16")
    threaded = Learner(small_settings(parallel_update="on", **sizes), spec_for(small_settings()))
    assert threaded.manual is not None and not threaded.manual.fused()  # the helper takes one head
    threaded.helper.close()
    stats, grads = {}, {}
    for fuse_heads in (True, False):
        learner = _learner(vector_chunks, fuse_heads=fuse_heads, parallel_update="off", **sizes)
        assert learner.manual is not None
        torch.manual_seed(7)  # the update's noise, from torch's global generator
        stats[fuse_heads] = learner.manual.grads(learner.replay.sample(256))
        grads[fuse_heads] = [p.grad.clone() for p in learner.loss.parameters() if p.grad is not None]
    torch.testing.assert_close(stats[True], stats[False], rtol=rtol, atol=1e-6)
    assert len(grads[True]) == len(grads[False]) > 10  # every trainable tensor
    for fused, per_head in zip(grads[True], grads[False], strict=True):
        scale = per_head.abs().max().item()
        torch.testing.assert_close(fused, per_head, rtol=rtol, atol=rtol * scale)


def test_a_task_runs_once_on_whichever_thread_claims_it_and_passes_its_error_on() -> None:
    threads: list[str] = []
    task = Task(lambda: threads.append(threading.current_thread().name) or len(threads))
    assert task.result() == 1 and task.result() == 1  # ran here, once
    assert threads == [threading.current_thread().name]
    helper = UpdateHelper(cpus=set())
    try:
        done = helper.submit(lambda: threading.current_thread().name)
        assert done.result() in (threading.current_thread().name, "learner-update-helper")

        def fails() -> None:
            raise ValueError("bad batch")

        with pytest.raises(ValueError, match="bad batch"):
            helper.submit(fails).result()
    finally:
        helper.close()


def test_a_helper_task_runs_in_the_submitters_grad_mode() -> None:
    helper = UpdateHelper(cpus=set())
    try:
        with torch.no_grad():
            task = helper.submit(torch.is_grad_enabled)
        assert task.result() is False
        assert helper.submit(torch.is_grad_enabled).result() is True
    finally:
        helper.close()


@pytest.mark.parametrize(
    ("flags", "warned"), [({"avx2", "fma"}, True), ({"avx2", "avx512_bf16"}, False), ({"amx_bf16"}, False)]
)
def test_bf16_on_a_cpu_without_native_bf16_warns_at_start_with_the_measured_cost(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture, flags: set[str], warned: bool
) -> None:
    monkeypatch.setattr(learner.config, "cpu_flags", lambda: flags)  # the probe, simulated
    with caplog.at_level(logging.WARNING, logger="learner.core"):
        settings = small_settings(precision="bf16")
        Learner(settings, spec_for(settings), device=torch.device("cpu"))
        settings = small_settings(precision="fp32")
        Learner(settings, spec_for(settings), device=torch.device("cpu"))
    messages = [r.getMessage() for r in caplog.records if "bf16" in r.getMessage()]
    if not warned:
        assert messages == []
        return
    (message,) = messages  # the bf16 learner's only
    assert "no AMX" in message and "avx512_bf16" in message
    cost = float(message.split("takes ")[1].split("x the fp32")[0])
    assert cost > 0


@pytest.mark.parametrize(
    ("flags", "dtype"),
    [
        ({"avx2", "fma"}, torch.float32),
        ({"avx2", "avx512_bf16"}, torch.bfloat16),
        ({"amx_bf16"}, torch.bfloat16),
    ],
)
def test_auto_precision_picks_bf16_where_the_cpu_multiplies_it_natively(
    monkeypatch: pytest.MonkeyPatch, flags: set[str], dtype: torch.dtype
) -> None:
    monkeypatch.setattr(learner.config, "cpu_flags", lambda: flags)  # the probe, simulated
    cpu = torch.device("cpu")
    assert small_settings(precision="auto").torch_precision(cpu) == dtype
    # the explicit settings ignore the CPU
    assert small_settings(precision="fp32").torch_precision(cpu) == torch.float32
    assert small_settings(precision="bf16").torch_precision(cpu) == torch.bfloat16


@pytest.mark.parametrize(
    ("cpuinfo", "model"),
    [
        (
            "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\nmodel\t\t: 2\n"
            "model name\t: AMD EPYC\n\nprocessor\t: 1\ncpu family\t: 25\n",
            "AMD EPYC (family 26, model 2)",  # the first processor's, where a VM names no generation
        ),
        ("processor\t: 0\nmodel name\t: Neoverse-N1\n", "Neoverse-N1"),  # no family numbers
        (None, "unknown"),
    ],
)
def test_the_cpu_model_names_its_family_and_model(tmp_path: Path, cpuinfo: str | None, model: str) -> None:
    path = tmp_path / "cpuinfo"
    if cpuinfo is not None:
        path.write_text(cpuinfo)
    assert learner.config.cpu_model(path) == model


def _probe_run(probe: HelperProbe, seconds_per_step: dict[str, float], phases: int) -> list[str]:
    """``phases`` phases of 64 env steps on a simulated clock, each taking its mode's time; the
    modes the probe chose, phase by phase."""
    now, steps, modes = 0.0, 0, []
    for _ in range(phases):
        helper = probe.helper_for_phase(now, steps)
        mode = "helper" if helper is probe.helpers["helper"] else "inline"
        modes.append(mode)
        now += 64 * seconds_per_step[mode]
        steps += 64
    return modes


@pytest.mark.parametrize(("faster", "chosen"), [("helper", "helper"), ("inline", "inline"), (None, "inline")])
def test_the_probe_keeps_whichever_trains_faster_and_measures_again_later(
    faster: str | None, chosen: str
) -> None:
    probe = HelperProbe(InlineHelper(), InlineHelper())  # two distinct objects stand for the two modes
    slow, fast = 1 / 30, 1 / 40
    times = {"inline": slow, "helper": slow} | ({faster: fast} if faster else {})
    settle, window, rounds = probe.SETTLE_PHASES, probe.WINDOW_PHASES, probe.ROUNDS
    probed = settle + 2 * rounds * window
    modes = _probe_run(probe, times, probed + probe.REPROBE_PHASES)
    assert modes[:settle] == ["inline"] * settle  # the warm-up's backlog runs inline
    windows = [modes[settle + w * window : settle + (w + 1) * window] for w in range(2 * rounds)]
    assert windows == [[("inline", "helper")[w % 2]] * window for w in range(2 * rounds)]
    assert probe.decisions == 1 and probe.chosen == chosen
    assert len(probe.rates["inline"]) == len(probe.rates["helper"]) == rounds
    assert probe.rates["inline"][0] == pytest.approx(1 / times["inline"])
    assert set(modes[probed:]) == {chosen}
    # the load changes: now the other mode is faster, and the next probe finds it
    other = "inline" if chosen == "helper" else "helper"
    modes = _probe_run(probe, {chosen: slow, other: fast}, 2 * rounds * window + 1)
    assert probe.decisions == 2 and probe.chosen == other and modes[-1] == other


def test_auto_on_a_cpu_probes_and_its_updates_are_the_single_threaded_ones(
    vector_chunks: list[TransitionChunk], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(HelperProbe, "SETTLE_PHASES", 1)
    monkeypatch.setattr(HelperProbe, "WINDOW_PHASES", 1)
    monkeypatch.setattr(HelperProbe, "ROUNDS", 1)
    common = {"learning_starts": 0, "seed": 3, "hidden": (500, 300), "batch_size": 256}
    # One learner after the other: each seeds torch's global generator, whose noise the updates draw.
    probed = Learner(small_settings(parallel_update="auto", **common), spec_for(small_settings()))
    assert probed.probe is not None and probed.manual is not None
    probed.manual.fuse_heads = False  # inline per head, the helper's layout, so that bit for bit holds
    # inline until the probe chooses: a standalone learner (the benchmarks') runs as with PARALLEL_UPDATE=off
    assert isinstance(probed.helper, InlineHelper) and probed.metrics()["update_helper"] == 0
    used = []
    for chunk in vector_chunks:
        probed.ingest(chunk)
    for _ in range(5):  # settle, an inline window, a helper window, the choice, the choice
        probed.train_phase()
        used.append(probed.metrics()["update_helper"])
    assert used[:3] == [0, 0, 1] and probed.probe.decisions == 1
    serial = Learner(small_settings(parallel_update="off", **common), spec_for(small_settings()))
    assert serial.probe is None and serial.manual is not None
    serial.manual.fuse_heads = False
    for chunk in vector_chunks:
        serial.ingest(chunk)
    for _ in range(5):
        serial.train_phase()
    for key, value in serial.loss.state_dict().items():
        assert torch.equal(value, probed.loss.state_dict()[key]), key


class _StopAfter(threading.Event):
    """A stop that is set once ``learner`` has made ``updates`` updates (as a Ctrl-C mid-phase)."""

    def __init__(self, learner: Learner, updates: int) -> None:
        super().__init__()
        self.learner, self.updates = learner, updates

    def is_set(self) -> bool:
        return self.learner.counters.updates >= self.updates


@pytest.mark.parametrize("parallel_update", ["off", "on"])
def test_a_phase_told_to_stop_ends_with_the_batch_drawn_and_draws_no_more(
    vector_chunks: list[TransitionChunk], parallel_update: str
) -> None:
    settings = {"parallel_update": parallel_update, "gradient_steps": 16, "train_every": 1}
    stopped = _learner(vector_chunks, **settings)
    torch.manual_seed(7)  # the updates' noise, from torch's global generator
    stopped.train_phase(stop=_StopAfter(stopped, 3))  # set during the 3rd: the 4th's batch was drawn
    assert stopped.counters.updates == 4 and stopped.counters.version == 1
    after_stop = torch.stack(stopped.updates(1))
    # The 4 updates are 4 plain updates', and no batch was drawn beyond them: the next update, and
    # every weight after it, are those of a learner that never stopped.
    plain = _learner(vector_chunks, **settings)
    torch.manual_seed(7)
    plain.updates(4)
    assert torch.equal(after_stop, torch.stack(plain.updates(1)))
    for key, value in plain.loss.state_dict().items():
        assert torch.equal(value, stopped.loss.state_dict()[key]), key
    stopped.train_phase(stop=_StopAfter(stopped, 0))  # set before the phase: no update, no version
    assert stopped.counters.updates == 5 and stopped.counters.version == 1
