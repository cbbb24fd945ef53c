"""The host-side observer of scripts/compose-check: joins the compose deployment's mesh through
router-a's published port, verifies the base station's signed round reports and the advice the
vehicles seal to it (``--advice-to observer``), and waits for N ok rounds whose adopted speed is
the oracle's (computed here from the zone's configured models, never taken from the base) and the
expected one.

    python scripts/compose_observe.py --key observer.key --connect tcp/127.0.0.1:7447 \\
        --config configs/paper_case1_group.toml --rounds 20 --expect-kmh 69.09 --out observe.json

Exit codes: 0 the rounds came; 1 a round's advice was wrong, or not enough rounds in time
(observe.json says which); 2 bad usage; 3 no router. The session waits for the router
(connect timeout -1), so it may start before ``docker compose up``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from mpccsas.errors import ConfigError
from mpccsas.optimum import grid_optimum
from nodes.net import keys as keyfiles
from nodes.net import lifecycle, zconfig
from nodes.net.output import write_json
from nodes.net.runtime import NodeRuntime
from nodes.net.zone_config import load as load_zone
from nodes.roles.models import resolve_model
from nodes.roles.observer import Observer, RoundView

BASE_ID = "base"
ADVICE_GRACE_S = 2.0  # an ok round whose advice is not all in by then is "unverified"
SPEED_TOL_KMH = 0.005  # --expect-kmh is given to two decimals


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    parser.add_argument("--key", type=Path, required=True, help="the observer's key file (provisioned with the fleet)")
    parser.add_argument("--connect", action="append", required=True, metavar="EP", help="router endpoint")
    parser.add_argument("--config", type=Path, default=Path("configs/paper_case1_group.toml"), help="the fleet's TOML")
    parser.add_argument("--rounds", type=int, default=20, help="ok rounds to wait for (default 20)")
    parser.add_argument("--expect-kmh", type=float, default=None, help="the advice every ok round must give")
    parser.add_argument("--timeout", type=float, default=180.0, help="give up after this many seconds")
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument("--log-level", default="WARNING")
    return parser.parse_args(argv)


def record(view: RoundView, zone_models: dict[str, Any], grid: Any) -> dict[str, Any]:
    assert view.report is not None
    rep = view.report
    members = list(rep["members"])
    advised, agree, latency_ms = view.adopted()
    oracle = None
    if members and all(m in zone_models for m in members):
        oracle = grid_optimum([zone_models[m] for m in members], grid)[1]
    return {"round": int(rep["r"]), "status": rep["status"], "members": members, "reason": rep["reason"],
            "advised_kmh": advised, "advice_agree": agree, "oracle_kmh": oracle, "latency_ms": latency_ms,
            "t_end": rep.get("t_end"), "advice_from": sorted(view.advice)}  # fmt: skip


def verdict(rec: dict[str, Any], expect: float | None) -> str:
    """``ok`` (verified, right), ``wrong``, ``unverified`` (advice missing) or the round's status."""
    if rec["status"] != "ok":
        return str(rec["status"])
    if rec["advised_kmh"] is None:
        # Members that disagree is a wrong round; advice not (yet) sealed to us is not.
        return "wrong" if set(rec["advice_from"]) >= set(rec["members"]) else "unverified"
    if rec["oracle_kmh"] is None or abs(rec["advised_kmh"] - rec["oracle_kmh"]) > 1e-9:
        return "wrong"
    if expect is not None and abs(rec["advised_kmh"] - expect) > SPEED_TOL_KMH:
        return "wrong"
    return "ok"


def observe(args: argparse.Namespace) -> int:
    log = lifecycle.setup_logging(args.log_level, node="compose-observe")
    if args.rounds < 1:
        raise ConfigError(f"--rounds: must be >= 1, got {args.rounds}")
    zone = load_zone(args.config)
    models = {vid: resolve_model(model) for vid, model in zone.vehicle_ids()}
    keys = keyfiles.load(args.key)
    if keys.role != "observer":
        raise ConfigError(f"--key: {args.key} is a {keys.role} key, not an observer key")
    for ep in args.connect:
        zconfig.validate_endpoint(ep, field="--connect")
    config = zconfig.build_config(zconfig.client_options(args.connect, connect_timeout_ms=zconfig.WAIT_FOREVER))
    done: dict[int, dict[str, Any]] = {}
    counts: dict[str, int] = {}
    result: dict[str, Any] = {"rounds_wanted": args.rounds, "expect_kmh": args.expect_kmh, "error": ""}
    t_start = time.time()
    lifecycle.install_signal_handlers()
    with lifecycle.open_session(config) as session:
        result["connected_wall"] = time.time()
        rt = NodeRuntime(session, zone.zone, keys, log)
        observer = Observer(rt, BASE_ID)
        lifecycle.ready("compose-observe", id=keys.identity.node_id, zone=zone.zone)
        deadline = time.monotonic() + args.timeout
        while counts.get("ok", 0) < args.rounds and not counts.get("wrong"):
            if time.monotonic() > deadline:
                got = counts.get("ok", 0)
                result["error"] = f"only {got} of {args.rounds} verified ok rounds in {args.timeout:.0f} s"
                break
            observer.poll(0.1)
            now = time.monotonic()
            for rid, view in sorted(observer.rounds.items()):
                over = view.report is not None and (view.complete() or now - view.reported_at > ADVICE_GRACE_S)
                if rid in done or not over:
                    continue
                rec = done[rid] = record(view, models, zone.round.grid)
                rec["verdict"] = verdict(rec, args.expect_kmh)
                counts[rec["verdict"]] = counts.get(rec["verdict"], 0) + 1
                if rec["verdict"] in ("ok", "wrong"):
                    print(f"round {rid} {rec['verdict']}: {rec['advised_kmh']} km/h, {len(rec['members'])} members, "
                          f"{rec['latency_ms']:.1f} ms", flush=True)  # fmt: skip
        result["rejected"] = dict(observer.rejected)
    rounds = [done[r] for r in sorted(done)]
    ok = [r for r in rounds if r["verdict"] == "ok"]
    if counts.get("wrong"):
        result["error"] = f"{counts['wrong']} round(s) with a wrong advice"
    first_ok = min((r["t_end"] for r in rounds if r["status"] == "ok" and r["t_end"]), default=None)
    result.update(
        started_wall=t_start,
        first_ok_wall=first_ok,
        counts=counts,
        advised_kmh=sorted({r["advised_kmh"] for r in ok}),
        oracle_kmh=sorted({r["oracle_kmh"] for r in ok}),
        members_max=max((len(r["members"]) for r in ok), default=0),
        latency_ms_p50=statistics.median(r["latency_ms"] for r in ok) if ok else None,
        rounds=rounds,
    )
    write_json(args.out, result)
    return 1 if result["error"] else 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        return observe(args)
    except ConfigError as exc:
        print(f"compose-observe: {exc}", file=sys.stderr)
        return 2
    except lifecycle.CannotConnectError as exc:
        print(f"compose-observe: {exc}", file=sys.stderr)
        return 3
    except lifecycle.Terminated:
        return 130


if __name__ == "__main__":
    sys.exit(main())
