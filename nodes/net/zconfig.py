"""The one place that turns node options into a :class:`zenoh.Config`.

Every node (router, base station, vehicle, dummy, bridge, bench) builds its session config here so
that the rules of the deployment hold everywhere: multicast scouting is off, endpoints are explicit,
and the same flags mean the same thing in every program.

Precedence, lowest first (as in the zenoh-python examples):

1. zenoh's built-in defaults, then the node's defaults (e.g. the router listens on
   ``tcp/127.0.0.1:7447``), which apply only where the config file says nothing;
2. a JSON5 config file (``--zenoh-config PATH``);
3. the flags (``--listen``, ``--connect``, ``--connect-timeout-ms``, ``--lease-ms``);
4. generic ``--cfg KEY:VALUE`` overrides, VALUE in JSON5
   (``--cfg 'transport/link/tx/lease:2000'``).

Settings forced on every config before step 4 (so only an explicit ``--cfg`` can undo them):
``scouting/multicast/enabled: false`` (no discovery, explicit endpoints only),
``scouting/gossip/enabled: false`` (a router must not learn and advertise other nodes' locators
behind our back) and ``scouting/delay: 0`` (with no scouting there is nothing to wait for; zenoh's
default makes a router's ``open`` take 500 ms).

A client whose config file sets no ``connect/retry`` gets :data:`CLIENT_RETRY` (it finds a
restarted router within a second, not zenoh's four).

Every error is a :class:`mpccsas.errors.ConfigError` that names the option and the rule.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

import zenoh

from mpccsas.errors import ConfigError
from nodes.net.limits import ZENOH_MAX_MESSAGE_BYTES

Mode = Literal["router", "client", "peer"]
MODES: tuple[Mode, ...] = get_args(Mode)

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where the router listens and clients connect unless told otherwise: loopback only."""

WAIT_FOREVER = -1
"""``connect/timeout_ms`` value that makes ``zenoh.open`` wait until a router is reachable."""

CLIENT_RETRY_KEY = "connect/retry"
CLIENT_RETRY = "{period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 2}"
"""A client's reconnect schedule once it has lost its router, unless its config file sets one:
zenoh's default backs off to one attempt every 4 s, so a client could find a restarted router
up to 4 s late; one TCP connect a second to a dead router costs nothing."""

# Locator protocols zenoh 1.x knows. Those in _IP_PROTOCOLS take host:port addresses.
_IP_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})
_PATH_PROTOCOLS = frozenset({"unixsock-stream", "unixpipe", "serial", "vsock"})
PROTOCOLS = _IP_PROTOCOLS | _PATH_PROTOCOLS

# Keys set before the overrides, in this order; see the module docstring for why.
_FORCED: tuple[tuple[str, str], ...] = (
    ("scouting/multicast/enabled", "false"),
    ("scouting/gossip/enabled", "false"),
    ("scouting/delay", "0"),
    # No frame of ours is larger (nodes/net/limits.py); zenoh's default would take 1 GiB.
    ("transport/link/rx/max_message_size", str(ZENOH_MAX_MESSAGE_BYTES)),
)


def validate_endpoint(endpoint: str, *, field: str = "endpoint", role: str = "connect") -> str:
    """Check that ``endpoint`` is a zenoh locator we can use and return it unchanged.

    The form is ``<protocol>/<address>[?<metadata>][#<config>]``. For ``tcp``, ``udp``, ``tls``,
    ``quic`` and ``ws`` the address is ``host:port`` or ``[ipv6]:port`` with a port in 1..65535
    (0 is also accepted when ``role`` is ``"listen"``: the OS picks one). For the other known
    protocols the address must be non-empty.

    Raises:
        ConfigError: naming ``field`` and the rule the endpoint breaks.
    """
    if not isinstance(endpoint, str) or not endpoint:
        raise ConfigError(f"{field}: an endpoint must be a non-empty string, got {endpoint!r}")
    proto, sep, rest = endpoint.partition("/")
    if not sep:
        raise ConfigError(f"{field}: {endpoint!r} is not of the form <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
    if proto not in PROTOCOLS:
        raise ConfigError(f"{field}: unknown protocol {proto!r} in {endpoint!r}; known: {', '.join(sorted(PROTOCOLS))}")
    address = rest.split("#", 1)[0].split("?", 1)[0]
    if not address:
        raise ConfigError(f"{field}: {endpoint!r} has an empty address")
    if proto in _IP_PROTOCOLS:
        _validate_host_port(address, endpoint=endpoint, field=field, role=role)
    return endpoint


def _validate_host_port(address: str, *, endpoint: str, field: str, role: str) -> None:
    if address.startswith("["):
        host, bracket, port_text = address[1:].partition("]")
        if not bracket or not port_text.startswith(":"):
            raise ConfigError(f"{field}: {endpoint!r}: an IPv6 address is written [addr]:port")
        port_text = port_text[1:]
        try:
            ipaddress.IPv6Address(host)
        except ValueError:
            raise ConfigError(f"{field}: {endpoint!r}: {host!r} is not an IPv6 address") from None
    else:
        host, colon, port_text = address.rpartition(":")
        if not colon or not host:
            raise ConfigError(f"{field}: {endpoint!r}: the address must be host:port")
        if ":" in host:
            raise ConfigError(f"{field}: {endpoint!r}: write an IPv6 address as [addr]:port")
    if not port_text.isdigit():
        raise ConfigError(f"{field}: {endpoint!r}: port {port_text!r} is not a number")
    port = int(port_text)
    lowest = 0 if role == "listen" else 1
    if not lowest <= port <= 65535:
        raise ConfigError(f"{field}: {endpoint!r}: port must be in {lowest}..65535, got {port}")


def parse_override(text: str) -> tuple[str, str]:
    """Split a ``KEY:VALUE`` override into ``(key, json5_value)``.

    The split is at the first colon (config keys never contain one; values such as endpoints may).
    The value is checked by zenoh when the config is built, not here.

    Raises:
        ConfigError: if there is no colon, or the key or the value is empty.
    """
    key, sep, value = text.partition(":")
    key = key.strip().strip("/")
    if not sep or not key or not value.strip():
        raise ConfigError(f"--cfg: {text!r} is not KEY:VALUE with a JSON5 VALUE, e.g. 'transport/link/tx/lease:2000'")
    return key, value


@dataclass(frozen=True, slots=True)
class ZenohOptions:
    """What a node asks of its zenoh session; validated on construction.

    ``None`` means "not given on the command line": the file, then the node's default, decides.

    Attributes:
        mode: ``"router"``, ``"client"`` or ``"peer"``.
        listen: endpoints to listen on.
        connect: endpoints to connect to.
        connect_timeout_ms: how long ``zenoh.open`` tries to connect: 0 fails at once,
            :data:`WAIT_FOREVER` (-1) waits until a router is reachable.
        lease_ms: link lease (``transport/link/tx/lease``): how long a silent peer is presumed
            alive.
        config_file: a zenoh JSON5 config file loaded before the flags.
        overrides: ``(key, json5 value)`` pairs applied last.
        default_listen, default_connect: the node's defaults, used only where neither the flags
            nor the file give endpoints.

    Raises:
        ConfigError: on an unknown mode, a bad endpoint, a timeout below -1 or a lease below 1.
    """

    mode: Mode
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    connect_timeout_ms: int | None = None
    lease_ms: int | None = None
    config_file: Path | None = None
    overrides: tuple[tuple[str, str], ...] = ()
    default_listen: tuple[str, ...] = ()
    default_connect: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"mode: must be one of {', '.join(MODES)}, got {self.mode!r}")
        for endpoint in self.default_listen:
            validate_endpoint(endpoint, field="default listen endpoint", role="listen")
        for endpoint in self.default_connect:
            validate_endpoint(endpoint, field="default connect endpoint", role="connect")
        for endpoint in self.listen or ():
            validate_endpoint(endpoint, field="--listen", role="listen")
        for endpoint in self.connect or ():
            validate_endpoint(endpoint, field="--connect", role="connect")
        timeout = self.connect_timeout_ms
        if timeout is not None and (_not_int(timeout) or timeout < WAIT_FOREVER):
            raise ConfigError(f"--connect-timeout-ms: must be an integer >= -1 (-1 waits forever), got {timeout!r}")
        if self.lease_ms is not None and (_not_int(self.lease_ms) or self.lease_ms < 1):
            raise ConfigError(f"--lease-ms: must be a positive integer, got {self.lease_ms!r}")


def _not_int(value: object) -> bool:
    # bool is an int subclass; True is not a timeout.
    return not isinstance(value, int) or isinstance(value, bool)


def build_config(
    options: ZenohOptions,
    *,
    default_listen: Sequence[str] | None = None,
    default_connect: Sequence[str] | None = None,
) -> zenoh.Config:
    """Build the :class:`zenoh.Config` for ``options`` (precedence in the module docstring).

    The default endpoints (``options.default_listen``/``default_connect``, or these arguments
    when given) apply only when neither the flags nor the config file set those endpoints (an
    unset key reads the same as in a fresh ``zenoh.Config()``).

    Raises:
        ConfigError: if the file cannot be loaded, a default endpoint is invalid, or zenoh rejects
            a value or an override key (the message names it).
    """
    if default_listen is None:
        default_listen = options.default_listen
    if default_connect is None:
        default_connect = options.default_connect
    if options.config_file is not None:
        try:
            config = zenoh.Config.from_file(str(options.config_file))
        except zenoh.ZError as exc:
            raise ConfigError(f"--zenoh-config: cannot load {options.config_file}: {zenoh_reason(exc)}") from exc
    else:
        config = zenoh.Config()
    pristine = zenoh.Config()

    _insert(config, "mode", json.dumps(options.mode), field="mode")
    for key, given, default, role in (
        ("listen/endpoints", options.listen, default_listen, "listen"),
        ("connect/endpoints", options.connect, default_connect, "connect"),
    ):
        field = f"--{role}"
        if given is not None:
            _insert(config, key, json.dumps(list(given)), field=field)
        elif default and config.get_json(key) == pristine.get_json(key):
            for endpoint in default:
                validate_endpoint(endpoint, field=f"default {role} endpoint", role=role)
            _insert(config, key, json.dumps(list(default)), field=field)
    if options.connect_timeout_ms is not None:
        _insert(
            config,
            "connect/timeout_ms",
            str(options.connect_timeout_ms),
            field="--connect-timeout-ms",
        )
    if options.lease_ms is not None:
        _insert(config, "transport/link/tx/lease", str(options.lease_ms), field="--lease-ms")
    if options.mode == "client" and config.get_json(CLIENT_RETRY_KEY) == pristine.get_json(CLIENT_RETRY_KEY):
        _insert(config, CLIENT_RETRY_KEY, CLIENT_RETRY, field=CLIENT_RETRY_KEY)
    for key, value in _FORCED:
        _insert(config, key, value, field=key)
    for key, value in options.overrides:
        _insert(config, key, value, field=f"--cfg {key}")
    return config


def _insert(config: zenoh.Config, key: str, value: str, *, field: str) -> None:
    try:
        config.insert_json5(key, value)
    except zenoh.ZError as exc:
        raise ConfigError(f"{field}: zenoh rejected {key} = {value}: {zenoh_reason(exc)}") from exc


def zenoh_reason(exc: BaseException) -> str:
    """The message of a zenoh error without the Rust source locations zenoh appends."""
    return str(exc).split(" at /", 1)[0].strip()


def add_zenoh_arguments(
    parser: argparse.ArgumentParser,
    *,
    listen: bool = True,
    connect: bool = True,
    default_listen: Sequence[str] = (),
    default_connect: Sequence[str] = (),
) -> None:
    """Add the zenoh flags all nodes share to ``parser``; read them with :func:`options_from_args`.

    ``default_listen``/``default_connect`` are shown in the help and carried to
    :func:`options_from_args` (the flags' own argparse defaults stay ``None``, so that a config
    file can still provide the endpoints).
    """
    parser.set_defaults(zenoh_default_listen=tuple(default_listen), zenoh_default_connect=tuple(default_connect))
    group = parser.add_argument_group("zenoh")
    if listen:
        group.add_argument(
            "--listen",
            action="append",
            metavar="ENDPOINT",
            help="endpoint to listen on, repeatable"
            + (f" (default: {', '.join(default_listen)})" if default_listen else ""),
        )
    if connect:
        group.add_argument(
            "--connect",
            action="append",
            metavar="ENDPOINT",
            help="endpoint to connect to, repeatable"
            + (f" (default: {', '.join(default_connect)})" if default_connect else ""),
        )
        group.add_argument(
            "--connect-timeout-ms",
            type=int,
            metavar="MS",
            help="how long to try to reach the endpoints at start; -1 waits forever",
        )
    group.add_argument(
        "--lease-ms",
        type=int,
        metavar="MS",
        help="link lease: a peer silent this long is declared gone (zenoh default 10000)",
    )
    group.add_argument("--zenoh-config", type=Path, metavar="PATH", help="zenoh JSON5 config file, read first")
    group.add_argument(
        "--cfg",
        action="append",
        metavar="KEY:VALUE",
        help="any zenoh config change, VALUE in JSON5, applied last, repeatable, "
        "e.g. --cfg 'transport/link/tx/lease:2000'",
    )


def options_from_args(args: argparse.Namespace, *, mode: Mode) -> ZenohOptions:
    """Read the flags added by :func:`add_zenoh_arguments` into validated :class:`ZenohOptions`.

    The node defaults given to :func:`add_zenoh_arguments` come along, so
    ``build_config(options_from_args(args, mode=...))`` is all a node needs.

    Raises:
        ConfigError: if a flag value breaks a rule.
    """
    listen: list[str] | None = getattr(args, "listen", None)
    connect: list[str] | None = getattr(args, "connect", None)
    return ZenohOptions(
        mode=mode,
        listen=tuple(listen) if listen is not None else None,
        connect=tuple(connect) if connect is not None else None,
        connect_timeout_ms=getattr(args, "connect_timeout_ms", None),
        lease_ms=getattr(args, "lease_ms", None),
        config_file=getattr(args, "zenoh_config", None),
        overrides=tuple(parse_override(text) for text in getattr(args, "cfg", None) or ()),
        default_listen=getattr(args, "zenoh_default_listen", ()),
        default_connect=getattr(args, "zenoh_default_connect", ()),
    )


def client_options(
    connect: Sequence[str],
    *,
    connect_timeout_ms: int | None = None,
    lease_ms: int | None = None,
) -> ZenohOptions:
    """Options for a plain client of the routers at ``connect`` (what most nodes are).

    Raises:
        ConfigError: as :class:`ZenohOptions`.
    """
    return ZenohOptions(
        mode="client",
        connect=tuple(connect),
        connect_timeout_ms=connect_timeout_ms,
        lease_ms=lease_ms,
    )
