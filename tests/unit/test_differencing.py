"""What the base station's one remaining choice reveals: which members take part in a round.

A base station that runs two rounds over member sets that differ by one car subtracts the two
aggregates. Under the public affine mask (the paper's configs) that difference is the car's
curve, exactly, to a passive base. Under a group mask each round has its own fresh key: the
aggregates are a1 (F + f) + c1 and a2 F + c2 with a1, a2, c1, c2 unknown to the base, so it
learns that f lies in the span of the two aggregates and a constant (f up to an affine map and
one unknown ratio), and the exact curve with any one member's help (who holds both keys).
README, threat model: "What the base station still chooses".
"""

from __future__ import annotations

import numpy as np

from mpccsas import masks
from mpccsas.basestation import RoundParams
from mpccsas.emissions import TABLE_I
from mpccsas.graph import Digraph
from mpccsas.grid import SpeedGrid
from mpccsas.messages import MaskMode
from tests.unit.test_rounds import build

GRID = SpeedGrid(5.0, 140.0, 20)
FLEET = [(f"{t}-1", TABLE_I[t]) for t in TABLE_I]
IDS = [v for v, _ in FLEET]
LEAVER = IDS[3]


def _two_rounds(mask: MaskMode) -> tuple[np.ndarray, np.ndarray, dict[str, object], list[bytes]]:
    params = RoundParams(grid=GRID, mask=mask, affine_a=2.0, affine_b=10.0)
    link, base, parts = build(FLEET, params, seed=4, dummy=False)
    curves, keys = [], []
    for members in (IDS, [v for v in IDS if v != LEAVER]):
        outcome = link.run_round(members, Digraph.ring(members))
        assert outcome.decided is not None
        curve = base.aggregate_curve()
        assert curve is not None
        curves.append(curve)
        keys.append(parts[IDS[0]]._round.group_key)  # what any one member holds (here: the leader)
    return curves[0], curves[1], parts, keys


def test_under_the_affine_mask_a_passive_base_reads_the_curve_of_a_car_that_left() -> None:
    with_it, without = _two_rounds(MaskMode.AFFINE)[:2]
    # g(x) = 2x + 10 per member: the difference is 2 f + 10, which the public mapping inverts
    recovered = (with_it - without - 10.0) / 2.0
    truth = dict(FLEET)[LEAVER](GRID.speeds())
    assert np.max(np.abs(recovered - truth)) < 1e-3


def test_under_a_group_mask_the_base_alone_is_one_ratio_away_and_base_plus_one_member_reads_it() -> None:
    with_it, without, _, keys = _two_rounds(MaskMode.GROUP)
    truth = dict(FLEET)[LEAVER](GRID.speeds())
    # the base alone: the plain difference is not the curve up to an affine map (the two
    # rounds' a differ) ...
    naive = with_it - without
    fit = np.polyfit(truth, naive, 1)
    assert np.max(np.abs(np.polyval(fit, truth) - naive)) > 10.0
    # ... but the curve does lie in the span of the two aggregates and a constant: one unknown
    # ratio away (README states this leak)
    basis = np.stack([with_it, without, np.ones_like(truth)], axis=1)
    coef, *_ = np.linalg.lstsq(basis, truth, rcond=None)
    assert np.max(np.abs(basis @ coef - truth)) < 1e-2
    # with one member's two keys: each aggregate unmasked, and their difference is the curve
    n = [len(IDS), len(IDS) - 1]
    plain = []
    for curve, key, rid_offset, count in zip((with_it, without), keys, (0, 1), n, strict=True):
        assert key is not None
        mask = masks.derive_mask(key, 1 + rid_offset, GRID.m, permute=False)
        a, b = mask.affine.a, mask.affine.b
        plain.append((curve - count * b) / a)
    assert np.max(np.abs(plain[0] - plain[1] - truth)) < 1e-2
