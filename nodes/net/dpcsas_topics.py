"""Key expressions of DP-CSAS over the network (the baseline), all under ``mpccsas/<zone>/dpcsas/``.

    dpcsas/base          base -> all vehicles    start, grad, stop (one key: one publisher, so
                                                 a vehicle sees them in the order they were put)
    dpcsas/speed/<id>    vehicle -> its hearers  s_i(k): each vehicle subscribes to the keys of
                                                 the vehicles it hears (its row of P)
    dpcsas/deriv/<id>    vehicle -> base         f_i'(s_i(k)) and the judge's flag
    dpcsas/report        base -> launcher        each run's stop again, for observers only
    dpcsas/final/<id>    vehicle -> launcher     the vehicle's final speed and what it put
    dpcsas/member/<id>   liveliness token        a DP-CSAS vehicle that can take part

Frames are plain msgpack (mpccsas/dpcsas_wire.py): the baseline carries no cryptography.
"""

from __future__ import annotations

from nodes.net.topics import PREFIX


def _root(zone: str) -> str:
    return f"{PREFIX}/{zone}/dpcsas"


def base(zone: str) -> str:
    return f"{_root(zone)}/base"


def speed(zone: str, node_id: str = "*") -> str:
    return f"{_root(zone)}/speed/{node_id}"


def deriv(zone: str, node_id: str = "*") -> str:
    return f"{_root(zone)}/deriv/{node_id}"


def report(zone: str) -> str:
    return f"{_root(zone)}/report"


def final(zone: str, node_id: str = "*") -> str:
    return f"{_root(zone)}/final/{node_id}"


def member(zone: str, node_id: str = "*") -> str:
    return f"{_root(zone)}/member/{node_id}"
