"""A corridor vehicle's routes and placement (nodes.roles.handover): where the bridge's
positions move it, and what never does."""

from __future__ import annotations

import pytest

from mpccsas.errors import ConfigError
from nodes.roles.handover import Placement, Route, parse_route, routes_by_zone


def test_route_parses_zone_base_and_endpoint() -> None:
    assert parse_route("km3=base-km3@tcp/10.0.3.1:7447") == Route("km3", "base-km3", "tcp/10.0.3.1:7447")


@pytest.mark.parametrize(
    "text",
    ["km3", "km3=base-km3", "=base@tcp/1.2.3.4:1", "km3=@tcp/1.2.3.4:1", "k m=base@tcp/1.2.3.4:1",
     "km3=base-km3@nowhere", "km3=base/x@tcp/1.2.3.4:1"],
)  # fmt: skip
def test_bad_routes_are_config_errors(text: str) -> None:
    with pytest.raises(ConfigError, match="--route"):
        parse_route(text)


def test_routes_need_the_first_zone_and_no_repeats() -> None:
    a, b = Route("a", "base-a", "tcp/1.2.3.4:1"), Route("b", "base-b", "tcp/1.2.3.5:1")
    assert routes_by_zone([a, b], "a") == {"a": a, "b": b}
    with pytest.raises(ConfigError, match="'c' has no --route"):
        routes_by_zone([a, b], "c")
    with pytest.raises(ConfigError, match="zone 'a' given twice"):
        routes_by_zone([a, a], "a")


def test_moves_only_where_positions_list_the_car() -> None:
    p = Placement("car", ["a", "b", "c"], "a")
    assert p.observe("a", 1, {"car", "other"}) is None  # already here
    assert p.observe("b", 1, {"other"}) is None  # not us
    assert p.observe("b", 2, {"car"}) == "b"
    assert p.current == "b" and p.epoch == 2
    assert p.observe("b", 3, {"car"}) is None
    assert p.observe("c", 4, {"car"}) == "c"


def test_older_positions_never_move_the_car_back() -> None:
    p = Placement("car", ["a", "b"], "a")
    assert p.observe("b", 10, {"car"}) == "b"
    assert p.observe("a", 9, {"car"}) is None  # a late frame of the zone it left
    assert p.observe("a", 10, {"car"}) is None  # the same epoch cannot place it twice
    assert p.current == "b"


def test_positions_of_a_zone_that_is_no_route_are_refused() -> None:
    p = Placement("car", ["a", "b"], "a")
    with pytest.raises(ValueError, match="not one of this vehicle's routes"):
        p.observe("x", 5, {"car"})
    assert p.current == "a" and p.epoch == -1
