"""Masks keep the arg-min; graph utilities: sinks, dummy, connectivity, exposure."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mpccsas.errors import ConfigError
from mpccsas.graph import BASE_STATION, Digraph
from mpccsas.masks import AffineMap, derive_mask

SECRET = bytes(range(32))


@given(st.lists(st.floats(0.0, 1e4), min_size=2, max_size=50), st.floats(0.01, 100), st.floats(-1e4, 1e4))
def test_affine_map_preserves_argmin(values: list[float], a: float, b: float) -> None:
    x = np.array(values)
    y = AffineMap(a, b).apply(x)
    assert y[np.argmin(x)] == pytest.approx(y.min())


@pytest.mark.parametrize("a", [0.0, -1.0, float("nan"), float("inf")])
def test_affine_map_rejects_bad_slope(a: float) -> None:
    with pytest.raises(ConfigError):
        AffineMap(a, 0.0)


def test_derived_mask_is_deterministic_secret_dependent_and_invertible() -> None:
    m1 = derive_mask(SECRET, 5, 40, permute=True)
    m2 = derive_mask(SECRET, 5, 40, permute=True)
    other_round = derive_mask(SECRET, 6, 40, permute=True)
    other_secret = derive_mask(bytes(32), 5, 40, permute=True)
    assert m1.affine == m2.affine and np.array_equal(m1.permutation, m2.permutation)  # type: ignore[arg-type]
    assert m1.affine != other_round.affine and m1.affine != other_secret.affine
    assert not np.array_equal(m1.permutation, other_round.permutation)  # type: ignore[arg-type]
    assert sorted(m1.permutation.tolist()) == list(range(40))  # type: ignore[union-attr]
    x = np.random.default_rng(0).random(40)
    wire = m1.apply(x)
    assert m1.grid_index(int(np.argmin(wire))) == int(np.argmin(x))
    assert m1.affine.a > 0


def test_derive_mask_validates_secret() -> None:
    with pytest.raises(ConfigError):
        derive_mask(b"short", 1, 10, permute=False)


def test_ring_graph_is_strongly_connected_and_path_is_not() -> None:
    ids = [f"v{i}" for i in range(6)]
    ring = Digraph.ring(ids)
    assert ring.is_strongly_connected()
    assert ring.out_neighbours("v5") == ("v0",) and ring.in_neighbours("v0") == ("v5",)
    path = Digraph.from_edges(ids, {ids[i]: [ids[i + 1]] for i in range(5)})
    assert not path.is_strongly_connected()
    assert path.sinks() == ("v5",)


def test_dummy_attaches_only_to_sinks() -> None:
    g = Digraph.from_edges(["a", "b", "c"], {"a": ["b"], "b": []})
    d = g.with_dummy("dummy")
    assert d.out["b"] == ("dummy",) and d.out["c"] == ("dummy",) and d.out["a"] == ("b",)
    assert d.out["dummy"] == () and "dummy" in d.nodes
    with pytest.raises(ConfigError):
        g.with_dummy("a")


def test_exposure_is_base_plus_in_and_out_neighbours() -> None:
    g = Digraph.from_edges(["a", "b", "c", "d"], {"a": ["b", "c"], "d": ["a"], "b": ["a"], "c": ["d"]})
    assert g.exposure("a") == frozenset({BASE_STATION, "b", "c", "d"})
    assert g.exposure("c") == frozenset({BASE_STATION, "a", "d"})


def test_from_edges_rejects_bad_graphs() -> None:
    with pytest.raises(ConfigError, match="outside"):
        Digraph.from_edges(["a"], {"a": ["z"]})
    with pytest.raises(ConfigError, match="self-loop"):
        Digraph.from_edges(["a"], {"a": ["a"]})
    with pytest.raises(ConfigError, match="unknown"):
        Digraph.from_edges(["a"], {"q": ["a"]})


def test_coalition_sizes_count_the_dummy_as_the_base_station() -> None:
    ring = Digraph.ring(["a", "b", "c"])
    assert ring.coalition_sizes() == {"a": 3, "b": 3, "c": 3}  # base + in + out
    # c hears nobody and tells only the dummy: the base station alone could rebuild its vector
    lonely = Digraph.from_edges(["a", "b", "c"], {"a": ["b"], "b": ["a"]}).with_dummy("dummy")
    sizes = lonely.coalition_sizes(base_side=["dummy"])
    assert sizes == {"a": 2, "b": 2, "c": 1} and "dummy" not in sizes
