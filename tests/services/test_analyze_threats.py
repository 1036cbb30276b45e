"""make analyze THREATS=uniform: each challenging episode's threat from a ThreatBandit at uniform
weights, on the real town env; a bad value is refused, naming the allowed ones."""

from collections import Counter

import gymnasium
import numpy as np
import pytest

import actors  # noqa: F401  (registers the env)
from services.analyze import THREAT_SOURCES, Scenes
from services.analyze import main as analyze_main
from services.threat_bandit import THREAT_KEYS

DRAWS = 140
"""Challenging episodes drawn: at 1/7 each, a threat is missed with probability 7 (6/7)^140 < 1e-8."""


def test_uniform_threats_draw_every_threat_and_the_table_draws_none():
    env = gymnasium.make("vilta/Town-v0", config={"map": "town-a"})
    world = env.unwrapped
    uniform, table = Scenes(threats="uniform"), Scenes(threats="table")
    rng, draw_rng = np.random.default_rng(0), np.random.default_rng(1)
    first = Counter()
    for _ in range(DRAWS):
        spec = uniform.challenging(world, rng, draw_rng)
        assert spec.kind == "challenging"
        assert sorted(d.key for d in spec.threats) == sorted(THREAT_KEYS)  # every one, as fallbacks
        assert all(d.probability == pytest.approx(1.0 / len(THREAT_KEYS)) for d in spec.threats)
        first[spec.threats[0].key] += 1
    assert set(first) == set(THREAT_KEYS), first
    assert table.challenging(world, np.random.default_rng(0), draw_rng).threats is None
    # the table's episodes are the same scenes: only the threats differ
    same = uniform.challenging(world, np.random.default_rng(0), np.random.default_rng(1))
    assert same.model_copy(update={"threats": None}) == table.challenging(
        world, np.random.default_rng(0), draw_rng
    )
    env.close()


def test_a_bad_threats_value_is_refused_naming_the_allowed_ones(capsys):
    with pytest.raises(SystemExit) as exit_:
        analyze_main(["--n", "2", "--threats", "bandit"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "bandit" in err and all(name in err for name in THREAT_SOURCES)
    with pytest.raises(ValueError, match="threats 'bandit' is not known; allowed: table, uniform"):
        Scenes(threats="bandit")
