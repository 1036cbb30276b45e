"""The LQR's backward Riccati sweep as plain float arithmetic (:func:`.lqr._riccati_gains` calls it).

Generated: ``tests/editor_service/test_riccati_sweep.py`` holds the generator and checks that this
file is what it writes (compared as syntax trees, so ruff's formatting does not matter). Every entry
of ``P A``, ``G``, ``K`` and the updated ``P`` is spelt out for the sparsity of ``N_k`` and ``B``
(:data:`.lqr._N_ENTRIES`, :data:`.lqr._B_STATES`), so the sweep runs on local names: ~130
multiplications a step, faster in Python than numpy's per-call overhead on 5x5 products.

``steps`` is ``n.tolist()`` (T, 8), ``q`` the upper triangle of ``Q`` row by row, ``r`` ``R``'s entries.
"""


def riccati_sweep(
    steps: list[list[float]], dt: float, q: list[float], r: list[float]
) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
    r00, r01, r10, r11 = r
    q00, q01, q02, q03, q04, q11, q12, q13, q14, q22, q23, q24, q33, q34, q44 = q
    p00, p01, p02, p03, p04, p11, p12, p13, p14, p22, p23, p24, p33, p34, p44 = q
    dt2 = dt * dt
    gains = []
    for n02, n03, n04, n12, n13, n14, n23, n24 in reversed(steps):
        a02 = p02 + p00 * n02 + p01 * n12
        a03 = p03 + p00 * n03 + p01 * n13 + p02 * n23
        a04 = p04 + p00 * n04 + p01 * n14 + p02 * n24
        a12 = p12 + p01 * n02 + p11 * n12
        a13 = p13 + p01 * n03 + p11 * n13 + p12 * n23
        a14 = p14 + p01 * n04 + p11 * n14 + p12 * n24
        a22 = p22 + p02 * n02 + p12 * n12
        a23 = p23 + p02 * n03 + p12 * n13 + p22 * n23
        a24 = p24 + p02 * n04 + p12 * n14 + p22 * n24
        a32 = p23 + p03 * n02 + p13 * n12
        a33 = p33 + p03 * n03 + p13 * n13 + p23 * n23
        a34 = p34 + p03 * n04 + p13 * n14 + p23 * n24
        a42 = p24 + p04 * n02 + p14 * n12
        a43 = p34 + p04 * n03 + p14 * n13 + p24 * n23
        a44 = p44 + p04 * n04 + p14 * n14 + p24 * n24
        g00 = dt * p04
        g01 = dt * p14
        g02 = dt * a42
        g03 = dt * a43
        g04 = dt * a44
        g10 = dt * p03
        g11 = dt * p13
        g12 = dt * a32
        g13 = dt * a33
        g14 = dt * a34
        s00 = r00 + dt2 * p44
        s01 = r01 + dt2 * p34
        s10 = r10 + dt2 * p34
        s11 = r11 + dt2 * p33
        det = s00 * s11 - s01 * s10
        k00 = (s11 * g00 - s01 * g10) / det
        k01 = (s11 * g01 - s01 * g11) / det
        k02 = (s11 * g02 - s01 * g12) / det
        k03 = (s11 * g03 - s01 * g13) / det
        k04 = (s11 * g04 - s01 * g14) / det
        k10 = (s00 * g10 - s10 * g00) / det
        k11 = (s00 * g11 - s10 * g01) / det
        k12 = (s00 * g12 - s10 * g02) / det
        k13 = (s00 * g13 - s10 * g03) / det
        k14 = (s00 * g14 - s10 * g04) / det
        gains.append(((k00, k01, k02, k03, k04), (k10, k11, k12, k13, k14)))
        p00 = q00 + p00 - (g00 * k00 + g10 * k10)
        p01 = q01 + p01 - (g00 * k01 + g10 * k11)
        p02 = q02 + a02 - (g00 * k02 + g10 * k12)
        p03 = q03 + a03 - (g00 * k03 + g10 * k13)
        p04 = q04 + a04 - (g00 * k04 + g10 * k14)
        p11 = q11 + p11 - (g01 * k01 + g11 * k11)
        p12 = q12 + a12 - (g01 * k02 + g11 * k12)
        p13 = q13 + a13 - (g01 * k03 + g11 * k13)
        p14 = q14 + a14 - (g01 * k04 + g11 * k14)
        p22 = q22 + (a22 + n02 * a02 + n12 * a12) - (g02 * k02 + g12 * k12)
        p23 = q23 + (a23 + n02 * a03 + n12 * a13) - (g02 * k03 + g12 * k13)
        p24 = q24 + (a24 + n02 * a04 + n12 * a14) - (g02 * k04 + g12 * k14)
        p33 = q33 + (a33 + n03 * a03 + n13 * a13 + n23 * a23) - (g03 * k03 + g13 * k13)
        p34 = q34 + (a34 + n03 * a04 + n13 * a14 + n23 * a24) - (g03 * k04 + g13 * k14)
        p44 = q44 + (a44 + n04 * a04 + n14 * a14 + n24 * a24) - (g04 * k04 + g14 * k14)
    gains.reverse()  # swept from the last step back
    return gains
