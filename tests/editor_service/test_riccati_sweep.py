"""The committed Riccati sweep (``editor_service/postprocess/riccati_sweep.py``) is what its generator
writes: the generator lives here, and the file is compared with its output as a syntax tree."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np

from editor_service.postprocess import riccati_sweep as committed
from editor_service.postprocess.lqr import _B_STATES, _N_ENTRIES, _UPPER

SWEEP_FILE = Path(committed.__file__)


def sweep_source() -> str:
    """The source of ``riccati_sweep(steps, dt, q, r)``, the scalar sweep of ``lqr._riccati_gains``.

    ``steps`` is ``n.tolist()``, ``q`` the upper triangle of ``Q`` (``_UPPER``), ``r`` the entries of
    ``R`` row by row. Every entry of ``P A``, ``G``, ``K`` and the updated ``P`` follows one of a few
    formulas, written once here and spelt out per entry for the sparsity of ``_N_ENTRIES`` and
    ``_B_STATES``, so that the sweep runs as plain float arithmetic on local names (a helper
    called per row of ``P A`` and per row of ``K`` made it a third slower, comprehensions more).
    ``print(sweep_source())`` shows it.
    """
    states = range(5)
    n_columns = {j for _, j in _N_ENTRIES}

    def p(i: int, j: int) -> str:  # P is symmetric: its upper triangle's entry
        return f"p{min(i, j)}{max(i, j)}"

    def pa(i: int, j: int) -> str:  # (P A)_ij, which is P's own where N has nothing in column j
        return f"a{i}{j}" if j in n_columns else p(i, j)

    upper = [(i, j) for i in states for j in range(i, 5)]
    body = [  # P A = P + P N
        f"a{i}{j} = {' + '.join([p(i, j), *(f'{p(i, m)} * n{m}{j}' for m, c in _N_ENTRIES if c == j)])}"
        for i in states
        for j in sorted(n_columns)
    ]
    # G = B' P A: the rows of P A at the controls' states, times dt; S = R + B' P B
    body += [f"g{row}{j} = dt * {pa(state, j)}" for row, state in enumerate(_B_STATES) for j in states]
    body += [f"s{a}{b} = r{a}{b} + dt2 * {p(_B_STATES[a], _B_STATES[b])}" for a in (0, 1) for b in (0, 1)]
    body.append("det = s00 * s11 - s01 * s10")
    # K = S^-1 G, the 2x2 inverse written out: row a is (s_oo G_a - s_ao G_o) / det, o the other row
    body += [
        f"k{a}{j} = (s{1 - a}{1 - a} * g{a}{j} - s{a}{1 - a} * g{1 - a}{j}) / det"
        for a in (0, 1)
        for j in states
    ]
    rows = ", ".join(f"({', '.join(f'k{a}{j}' for j in states)})" for a in (0, 1))
    body.append(f"gains.append(({rows}))")
    # P <- Q + A' P A - G' K on the upper triangle, with (A' P A)_ij = (P A)_ij + sum_m N_mi (P A)_mj.
    # Each new entry reads only its own old one (N has nothing in columns 0 and 1), so they are
    # assigned one by one.
    for i, j in upper:
        terms = [f"n{m}{i} * {pa(m, j)}" for m, c in _N_ENTRIES if c == i]
        apa = f"({' + '.join([pa(i, j), *terms])})" if terms else pa(i, j)
        body.append(f"{p(i, j)} = q{i}{j} + {apa} - (g0{i} * k0{j} + g1{i} * k1{j})")
    q_names = ", ".join(f"q{i}{j}" for i, j in upper)
    p_names = ", ".join(p(i, j) for i, j in upper)
    n_names = ", ".join(f"n{i}{j}" for i, j in _N_ENTRIES)
    head = [
        "def riccati_sweep(",
        "    steps: list[list[float]], dt: float, q: list[float], r: list[float]",
        ") -> list[tuple[tuple[float, ...], tuple[float, ...]]]:",
        "    r00, r01, r10, r11 = r",
        f"    {q_names} = q",
        f"    {p_names} = q",
        "    dt2 = dt * dt",
        "    gains = []",
        f"    for {n_names} in reversed(steps):",
    ]
    tail = ["    gains.reverse()  # swept from the last step back", "    return gains"]
    return "\n".join([*head, *(f"        {line}" for line in body), *tail, ""])


def _function(tree: ast.Module) -> str:
    (fn,) = [n for n in tree.body if isinstance(n, ast.FunctionDef)]
    return ast.dump(fn)


def test_the_committed_sweep_is_the_generators_output() -> None:
    generated = ast.parse(sweep_source())
    on_disk = ast.parse(SWEEP_FILE.read_text())
    assert _function(on_disk) == _function(generated), (
        f"{SWEEP_FILE} differs from sweep_source(): write sweep_source() into it again (and ruff format it)"
    )


def test_the_comparison_can_fail() -> None:
    changed = sweep_source().replace("dt2 = dt * dt", "dt2 = dt + dt")
    assert _function(ast.parse(changed)) != _function(ast.parse(SWEEP_FILE.read_text()))


def test_the_sweep_runs_on_a_steady_straight_line() -> None:
    # N = 0 (no coupling): P stays Q + (the control's contributions); the gains are finite and
    # steer against a heading error
    steps = [[0.0] * len(_N_ENTRIES)] * 20
    q = np.diag([1.0, 1.0, 2.0, 0.5, 0.2])
    r = np.diag([0.3, 0.05])
    gains = committed.riccati_sweep(steps, 0.1, q[_UPPER].tolist(), r.ravel().tolist())
    assert len(gains) == 20 and all(len(k_rate) == 5 and len(k_acc) == 5 for k_rate, k_acc in gains)
    assert all(np.isfinite(np.array(g)).all() for g in gains)
    assert gains[0][0][4] > 0 and gains[0][1][3] > 0  # each control acts on the state it integrates into
