"""The fast closest-lane query gives exactly the stock answer."""

import itertools
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from actors.town.network import FastTownNetwork, TownNetwork
from actors.town.world import layout_of

LAYOUT = layout_of("town-a")
STOCK = TownNetwork(LAYOUT)
FAST = FastTownNetwork(LAYOUT)
X0, Y0, X1, Y1 = LAYOUT.bounds


@settings(max_examples=400, deadline=None)
@given(
    x=st.floats(X0 - 40, X1 + 40),
    y=st.floats(Y0 - 40, Y1 + 40),
    heading=st.one_of(st.none(), st.floats(-2 * math.pi, 2 * math.pi)),
)
def test_closest_lane_matches_stock(x, y, heading):
    position = np.array([x, y])
    assert FAST.get_closest_lane_index(position, heading) == STOCK.get_closest_lane_index(position, heading)


def test_closest_lane_on_lane_centres_and_shared_starts():
    # Points on lanes (where ties between overlapping connectors happen) and their start points.
    for spec in LAYOUT.lanes[::3]:
        for s in (0.0, spec.lane.length / 2, spec.lane.length):
            p = spec.lane.position(s, 0.3)
            h = spec.lane.heading_at(s)
            assert FAST.get_closest_lane_index(p, h) == STOCK.get_closest_lane_index(p, h)


def test_routes_keep_the_lane_discipline():
    kinds = {(x.start, x.end): x.kind for x in LAYOUT.lanes}
    routes = [
        FAST.shortest_route(a[1], b[0], lane_id=0)
        for a in FAST.road_lane_keys[::7]
        for b in FAST.road_lane_keys[::5]
        if a[:2] != b[:2]
    ]
    routes = [r for r in routes if r]
    assert len(routes) > 20
    for nodes in routes:
        _check_moves(nodes, kinds)


def _check_moves(nodes, kinds):
    for here, there in itertools.pairwise(nodes):
        if kinds[(here, there)] == "right":  # only where the centre lane has no left turn
            options = {kinds[(here, other)] for other in FAST.graph[here]}
            assert "left" not in options
