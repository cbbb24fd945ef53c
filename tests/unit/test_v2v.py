"""The V2V graph and zone membership (mpccsas.v2v)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mpccsas.v2v import adjacency, packet_error_rates, v2v_graph, zone_members


def brute_force(ids: list[str], points: list[tuple[float, float]], ranges: list[float]) -> dict[str, tuple[str, ...]]:
    """The definition, one pair at a time."""
    graph = {}
    for i, a in enumerate(ids):
        outs = []
        for j, b in enumerate(ids):
            d2 = (points[i][0] - points[j][0]) ** 2 + (points[i][1] - points[j][1]) ** 2
            if i != j and d2 <= ranges[i] ** 2:
                outs.append(b)
        graph[a] = tuple(sorted(outs))
    return dict(sorted(graph.items()))


def test_line_with_equal_ranges_is_symmetric() -> None:
    graph = v2v_graph(["a", "b", "c"], [0.0, 100.0, 250.0], 150.0)
    assert graph == {"a": ("b",), "b": ("a", "c"), "c": ("b",)}


def test_unequal_ranges_give_one_way_edges() -> None:
    # b hears a (a's radio reaches 200 m) but a does not hear b (b's reaches 50 m).
    graph = v2v_graph(["a", "b"], [0.0, 100.0], [200.0, 50.0])
    assert graph == {"a": ("b",), "b": ()}


def test_range_is_inclusive() -> None:
    assert v2v_graph(["a", "b"], [0.0, 100.0], 100.0) == {"a": ("b",), "b": ("a",)}
    assert v2v_graph(["a", "b"], [0.0, 100.0], 99.999) == {"a": (), "b": ()}


def test_two_dimensional_positions_use_euclidean_distance() -> None:
    points = [(0.0, 0.0), (30.0, 40.0), (60.0, 80.0)]  # 50 m apart in a line
    assert v2v_graph(["x", "y", "z"], points, 50.0) == {"x": ("y",), "y": ("x", "z"), "z": ("y",)}
    assert v2v_graph(["x", "y", "z"], points, 49.0) == {"x": (), "y": (), "z": ()}


def test_output_is_sorted_whatever_the_input_order() -> None:
    ids = ["veh.10", "veh.2", "veh.1", "truck.0"]
    x = [10.0, 20.0, 30.0, 40.0]
    graph = v2v_graph(ids, x, 1000.0)
    assert list(graph) == sorted(ids)
    for vid, outs in graph.items():
        assert outs == tuple(sorted(set(ids) - {vid}))
    perm = [2, 0, 3, 1]
    assert v2v_graph([ids[k] for k in perm], [x[k] for k in perm], 1000.0) == graph


def test_no_self_loops_and_isolated_vehicles_are_keys() -> None:
    graph = v2v_graph(["a", "b"], [0.0, 5000.0], 100.0)
    assert graph == {"a": (), "b": ()}
    assert v2v_graph([], np.empty(0), 100.0) == {}
    assert not adjacency([0.0, 0.0], 0.0).diagonal().any()


@given(
    st.lists(
        st.tuples(st.floats(-1000, 1000), st.floats(-20, 20), st.floats(0, 800, allow_subnormal=False)),
        max_size=25,
    )
)
def test_matches_brute_force(rows: list[tuple[float, float, float]]) -> None:
    ids = [f"v{k}" for k in range(len(rows))]
    points = [(x, y) for x, y, _ in rows]
    ranges = [r for _, _, r in rows]
    assert v2v_graph(ids, np.array(points).reshape(-1, 2), ranges) == brute_force(ids, points, ranges)


@pytest.mark.parametrize(
    ("ids", "positions", "ranges"),
    [
        (["a", "a"], [0.0, 1.0], 10.0),  # duplicate id
        (["a", "b"], [0.0], 10.0),  # too few positions
        (["a", "b"], [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], 10.0),  # 3-D
        (["a", "b"], [0.0, float("nan")], 10.0),
        (["a", "b"], [0.0, 1.0], -1.0),
        (["a", "b"], [0.0, 1.0], [10.0, 10.0, 10.0]),
        (["a", "b"], [0.0, 1.0], [10.0, float("inf")]),
    ],
)
def test_bad_inputs_raise(ids: list[str], positions: object, ranges: object) -> None:
    with pytest.raises(ValueError):
        v2v_graph(ids, positions, ranges)  # type: ignore[arg-type]


def test_two_hundred_vehicles_take_a_few_milliseconds() -> None:
    rng = np.random.default_rng(1)
    ids = [f"car.{k}" for k in range(200)]
    points = np.column_stack((rng.uniform(0, 5000, 200), rng.uniform(-8, 0, 200)))
    ranges = rng.uniform(200, 400, 200)
    best = float("inf")
    for _ in range(5):  # best of five, so a busy CI machine does not make it flaky
        t0 = time.perf_counter()
        v2v_graph(ids, points, ranges)
        best = min(best, time.perf_counter() - t0)
    assert best < 0.005


def test_zone_members_half_open_opted_in_sorted() -> None:
    ids = ["e", "d", "c", "b", "a"]
    x = [999.9, 1000.0, 2500.0, 4000.0, 3999.0]
    opted = {"a": True, "c": True, "d": True, "e": True, "b": True}
    assert zone_members(ids, x, 1000.0, 4000.0, opted) == ("a", "c", "d")


def test_zone_members_never_assume_opt_in() -> None:
    ids = ["a", "b", "c"]
    assert zone_members(ids, [1.0, 2.0, 3.0], 0.0, 10.0, {"a": True, "b": False}) == ("a",)


def test_zone_members_bad_inputs_raise() -> None:
    with pytest.raises(ValueError):
        zone_members(["a"], [1.0], 10.0, 0.0, {})
    with pytest.raises(ValueError):
        zone_members(["a", "b"], [1.0], 0.0, 10.0, {})
    with pytest.raises(ValueError):
        zone_members(["a", "a"], [1.0, 2.0], 0.0, 10.0, {})
    with pytest.raises(ValueError):
        zone_members(["a"], [float("nan")], 0.0, 10.0, {})


def test_packet_error_rates_follow_the_curve_by_distance() -> None:
    graph = {"a": ("b", "c"), "b": ("a",), "c": ()}
    x = {"a": 0.0, "b": 100.0, "c": 500.0}
    curve = [(0.0, 0.0), (200.0, 0.1), (400.0, 0.3)]
    per = packet_error_rates(graph, x, curve)
    assert per == {"a": [pytest.approx(0.05), pytest.approx(0.3)], "b": [pytest.approx(0.05)], "c": []}
    assert packet_error_rates(graph, x, []) == {}
