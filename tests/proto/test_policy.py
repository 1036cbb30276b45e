"""The policy network's codec and runner: exact round trip, layout checks, actions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from proto.policy import (
    PolicyNet,
    PolicyRunner,
    PolicySpec,
    WeightsHeader,
    decode_weights,
    encode_weights,
    relu_,
)

VECTOR = PolicySpec(obs_type="vector", vector_dim=77)
BEV = PolicySpec(obs_type="bev", vector_dim=77, bev_shape=(5, 120, 80), features=32, hidden=(64, 32))


def _header(spec: PolicySpec, version: int = 3) -> WeightsHeader:
    return WeightsHeader(
        version=version, updates=10, env_steps=20, learning=True, layout_hash=spec.layout_hash, spec=spec
    )


def _obs(spec: PolicySpec, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = {"vector": rng.normal(size=(batch, spec.vector_dim)).astype(np.float32)}
    if spec.bev_shape:
        obs["bev"] = (rng.random((batch, *spec.bev_shape)) > 0.5).astype(np.uint8) * 255
    return obs


@pytest.mark.parametrize("spec", [VECTOR, BEV], ids=["vector", "bev"])
def test_weights_round_trip_exact(spec: PolicySpec) -> None:
    net = PolicyNet(spec)
    header, state = decode_weights(encode_weights(net, _header(spec)))
    assert header == _header(spec)
    assert list(state) == list(net.state_dict())
    for key, value in net.state_dict().items():
        assert torch.equal(state[key], value)
    runner = PolicyRunner(spec)
    runner.load(encode_weights(net, _header(spec)))
    assert runner.version == 3
    for key, value in net.state_dict().items():
        assert torch.equal(runner.net.state_dict()[key], value)


def test_spec_json_round_trip_and_hash() -> None:
    assert PolicySpec.from_json(BEV.to_json()) == BEV
    assert BEV.layout_hash == PolicySpec.from_json(BEV.to_json()).layout_hash
    assert VECTOR.layout_hash != BEV.layout_hash
    with pytest.raises(ValueError, match="bev_shape"):
        PolicySpec(obs_type="bev", vector_dim=77)


def test_the_architecture_comes_from_the_weights_header() -> None:
    """An actor's runner starts from the env's shapes; a learner with other hidden sizes wins."""
    runner = PolicyRunner(VECTOR)
    other = PolicySpec(obs_type="vector", vector_dim=77, hidden=(64, 64))
    net = PolicyNet(other)
    runner.load(encode_weights(net, _header(other)))
    assert runner.version == 3 and runner.spec == other
    obs = {"vector": np.random.default_rng(0).normal(size=(5, 77)).astype(np.float32)}
    with torch.no_grad():
        expected = torch.tanh(net(torch.as_tensor(obs["vector"]))[0]).numpy()
    np.testing.assert_allclose(runner.act(obs, deterministic=True), expected, rtol=1e-6)


def test_weights_for_another_observation_are_a_clear_error() -> None:
    runner = PolicyRunner(VECTOR)
    other = PolicySpec(obs_type="vector", vector_dim=70)
    with pytest.raises(ValueError, match="vector_dim 70 vs 77"):
        runner.load(encode_weights(PolicyNet(other), _header(other)))
    assert runner.version == -1 and runner.spec == VECTOR


@pytest.mark.parametrize(
    ("mangle", "message"),
    [
        (lambda p: p[:3], "shorter"),
        (lambda p: p[:-4], "truncated"),
        (lambda p: p + b"\0", "trailing"),
        (lambda p: b"\xff\xff\xff\x7f" + p[4:], "runs past"),
        (lambda p: p[:4] + b"#" + p[5:], "not JSON"),
    ],
)
def test_malformed_weights(mangle, message: str) -> None:  # type: ignore[no-untyped-def]
    payload = encode_weights(PolicyNet(VECTOR), _header(VECTOR))
    with pytest.raises(ValueError, match=message):
        decode_weights(mangle(payload))


@pytest.mark.parametrize("spec", [VECTOR, BEV], ids=["vector", "bev"])
def test_act_shape_bounds_determinism(spec: PolicySpec) -> None:
    runner = PolicyRunner(spec, seed=0)
    obs = _obs(spec, 5)
    det = runner.act(obs, deterministic=True)
    assert det.shape == (5, 2) and det.dtype == np.float32
    assert np.array_equal(det, runner.act(obs, deterministic=True))
    loc, _ = runner.net(
        torch.from_numpy(obs["vector"]), torch.from_numpy(obs["bev"]) if "bev" in obs else None
    )
    np.testing.assert_allclose(det, torch.tanh(loc).detach().numpy(), atol=1e-6)
    sto = runner.act(obs)
    assert np.all(np.abs(sto) <= 1.0) and not np.array_equal(sto, runner.act(obs))
    rand = runner.random(4, np.random.default_rng(0))
    assert rand.shape == (4, 2) and np.all(np.abs(rand) <= 1.0)


def test_bf16_relu_on_the_bits_is_torchs_relu() -> None:
    """``relu_`` on bf16 (an int16 threshold on the bit patterns) against ``torch.relu``, over every
    one of the 65536 bf16 values: the same values (NaNs stay NaN; only -0.0 becomes +0.0) and, under
    autograd, the same gradient; fp32 is torch's own."""
    every = torch.arange(-32768, 32768, dtype=torch.int32).to(torch.int16).view(torch.bfloat16)
    want = torch.relu(every)
    got = relu_(every.clone())
    nan = want.isnan()
    assert torch.equal(got.isnan(), nan) and nan.sum() == 254
    assert torch.equal(got[~nan], want[~nan])
    assert got[~nan].view(torch.int16).min() == 0  # no -0.0 left, no negative number
    finite = every[every.isfinite()].clone()
    grad = torch.randn(finite.shape).to(torch.bfloat16)
    x = finite.clone().requires_grad_()
    torch.relu(x * 1).backward(grad)
    y = finite.clone().requires_grad_()
    relu_(y * 1).backward(grad)
    assert torch.equal(y.grad, x.grad)
    assert (x.grad != 0).any() and (x.grad == 0).any()
    with torch.no_grad():  # the no-grad path, in place
        z = finite.clone()
        assert relu_(z) is z and torch.equal(z, torch.relu(finite))
    fp32 = torch.randn(100)
    assert torch.equal(relu_(fp32.clone()), torch.relu(fp32))
