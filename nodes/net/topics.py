"""Key expressions: every topic the nodes use, in one place.

    mpccsas/<zone>/base/announce       base -> observers Announce (signed)
    mpccsas/<zone>/base/result         base -> observers Result | Abort (signed)
    mpccsas/<zone>/seat/<node>         base -> one       Seat (with the announce; its neighbours, proved
                                                         against the roster), then the node's copy of
                                                         the Result | Abort; MAC'd for the node
    mpccsas/<zone>/share/<recipient>   vehicle -> one    Share (vector sealed to the recipient)
    mpccsas/<zone>/gkey/<recipient>    leader -> member  GroupKey (the round's group key, sealed)
    mpccsas/<zone>/nack/<recipient>    member -> peer    Nack: resend the share/key I still wait for
    mpccsas/<zone>/aggregate           vehicle -> base   Aggregate (sealed to the base station)
    mpccsas/<zone>/member/<id>         liveliness token of a vehicle that opted in
    mpccsas/<zone>/cert/<id>           queryable: the node's CA-signed certificate
    mpccsas/<zone>/checkin/<id>        queryable: a member's answer to the base's check-in challenge
                                       (the query carries a nonce; the reply is the member's signature)
    mpccsas/<zone>/advice/<id>/<to>    vehicle -> its car's driver (bridge/launcher): the adopted
                                       speed, sealed to <to>
    mpccsas/<zone>/report              base -> observers: one record per finished round
    mpccsas/<zone>/graph               bridge -> base: V2V graph snapshot of the zone, with an epoch
    mpccsas/<zone>/positions           bridge -> launcher: positions and participating cars

Everything the base station sends one member comes on that member's ``seat/`` key, so the member
takes it through one subscription (zenoh keeps a publisher's order only within one subscriber) and
an outcome is never overtaken by the next round's seat.
"""

from __future__ import annotations

PREFIX = "mpccsas"


def zone_root(zone: str) -> str:
    return f"{PREFIX}/{zone}"


def announce(zone: str) -> str:
    return f"{PREFIX}/{zone}/base/announce"


def result(zone: str) -> str:
    return f"{PREFIX}/{zone}/base/result"


def share(zone: str, recipient: str) -> str:
    return f"{PREFIX}/{zone}/share/{recipient}"


def groupkey(zone: str, recipient: str) -> str:
    return f"{PREFIX}/{zone}/gkey/{recipient}"


def seat(zone: str, node: str) -> str:
    return f"{PREFIX}/{zone}/seat/{node}"


def nack(zone: str, recipient: str) -> str:
    return f"{PREFIX}/{zone}/nack/{recipient}"


def aggregate(zone: str) -> str:
    return f"{PREFIX}/{zone}/aggregate"


def member(zone: str, node_id: str = "*") -> str:
    return f"{PREFIX}/{zone}/member/{node_id}"


def cert(zone: str, node_id: str = "*") -> str:
    return f"{PREFIX}/{zone}/cert/{node_id}"


def checkin(zone: str, node_id: str = "*") -> str:
    return f"{PREFIX}/{zone}/checkin/{node_id}"


def advice(zone: str, node_id: str = "*", recipient: str = "*") -> str:
    return f"{PREFIX}/{zone}/advice/{node_id}/{recipient}"


def report(zone: str) -> str:
    return f"{PREFIX}/{zone}/report"


def graph(zone: str) -> str:
    return f"{PREFIX}/{zone}/graph"


def positions(zone: str) -> str:
    return f"{PREFIX}/{zone}/positions"


def last_chunk(key: str) -> str:
    return key.rsplit("/", 1)[-1]
