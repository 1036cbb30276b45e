import numpy as np
import pytest

from actors.town.layout import MAPS, make_layout


@pytest.mark.parametrize("name", sorted(MAPS))
def test_maps_are_deterministic_and_connected(name):
    a, b = make_layout(name), make_layout(name)
    assert [(x.start, x.end, x.index) for x in a.lanes] == [(x.start, x.end, x.index) for x in b.lanes]
    starts = {}
    for spec in a.lanes:
        starts.setdefault((spec.start, spec.index), []).append(spec)
    for spec in a.lanes:  # every lane ends where each of its successors starts, with the same heading
        for nxt in starts.get((spec.end, spec.index), []):
            end = spec.lane.position(spec.lane.length, 0)
            assert np.linalg.norm(end - nxt.lane.position(0, 0)) < 1e-9
            dh = spec.lane.heading_at(spec.lane.length) - nxt.lane.heading_at(0)
            assert abs((dh + np.pi) % (2 * np.pi) - np.pi) < 1e-9


def test_maps_differ_in_size_and_block_length():
    sizes = {name: (len(make_layout(name).centres), make_layout(name).xs[1]) for name in MAPS}
    assert len({s[0] for s in sizes.values()}) == len(MAPS)
    assert len({round(s[1]) for s in sizes.values()}) == len(MAPS)


def test_border_junctions_have_fewer_arms():
    layout = make_layout("town-a")
    arms = {key: len(a) for key, a in layout.arms.items()}
    assert arms["x0y0"] == 2  # corner
    assert arms["x1y0"] == 3  # T-junction
    assert arms["x1y1"] == 4


def test_unknown_map_names_the_choices():
    with pytest.raises(ValueError, match="town-a"):
        make_layout("town-z")
