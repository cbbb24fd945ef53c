"""How every node process starts, announces readiness, logs, stops and exits.

A node's ``run`` looks like this::

    def run(args: argparse.Namespace) -> int:
        log = setup_logging(args.log_level, node="vehicle")
        return run_node(lambda: _serve(args), log=log)

    def _serve(args: argparse.Namespace) -> int:
        config = zconfig.build_config(...)          # ConfigError -> exit 2
        install_signal_handlers()                   # SIGTERM/SIGINT -> SystemExit
        with open_session(config) as session:       # cannot connect -> exit 3
            sub = session.declare_subscriber(...)   # channel handler, no callbacks needing puts
            ready("vehicle", zid=str(session.zid()))
            ...                                     # loop until a signal ends the block
        return ExitCode.OK

Why signals become ``SystemExit``: a process that exits with an open zenoh session holding
callback subscribers or queryables hangs for ever. Raising ``SystemExit`` in the main thread
unwinds the ``with zenoh.open(...)`` block, which closes the session before the interpreter
exits.

Which thread gets the signal matters. The kernel may deliver a process-directed SIGTERM to any
thread that does not block it, and zenoh runs its own threads (``app-0``, ``net-0``, ``acc-0``,
plus a Python thread for callbacks). Python then only sets a flag; a main thread sleeping in
``signal.pause()``, ``threading.Event.wait()`` or ``queue.get()`` without a timeout is never woken
and the process ignores the SIGTERM (seen under load; reproduced with ``tgkill`` to ``app-0``).
Hence:

- :func:`open_session` blocks the stop signals while ``zenoh.open`` starts zenoh's threads, which
  inherit that mask, so zenoh's own threads never take them;
- :func:`install_signal_handlers` also sets a wakeup fd, and :func:`wait_for_stop` blocks on it,
  so a signal taken by any other thread still wakes the main thread;
- zenoh's ``Handler.recv()`` polls Python's signal flag itself (a stop raises out of it), and
  ``queue.get(timeout=...)`` in a loop sees the flag at the latest when the timeout expires.

Exit codes (:class:`ExitCode`), the contract with launchers and tests:

====  ==================================================================================
0     ok, including a requested stop by SIGTERM or SIGINT
1     any other failure (a bug, an unexpected exception; logged with its traceback)
2     usage or configuration error (bad flag, bad endpoint, bad config file)
3     cannot connect: zenoh could not reach the connect endpoints or bind the listen ones
====  ==================================================================================

Readiness: a node prints exactly one line ``READY {json}`` on stdout once it can serve
(``{"node": name, "pid": ..., **info}``), then flushes. Other stdout lines may exist (zenoh's
own Rust logs, when enabled with ``RUST_LOG``, go to stdout), so readers look for the prefix.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import sys
from collections.abc import Callable, Iterable
from enum import IntEnum
from types import FrameType
from typing import Any, NoReturn

import zenoh

from mpccsas.errors import ConfigError, MpccsasError
from nodes.net.zconfig import zenoh_reason

EVENT_PREFIX = "EVENT "
"""Prefix of machine-readable event lines a node may print after its READY line."""
READY_PREFIX = "READY "
"""Prefix of the single readiness line a node prints on stdout."""


class ExitCode(IntEnum):
    """Process exit codes of every node (see the module docstring)."""

    OK = 0
    FAILURE = 1
    USAGE = 2
    CANNOT_CONNECT = 3


class CannotConnectError(MpccsasError):
    """``zenoh.open`` failed: no connect endpoint was reachable, or a listen endpoint was taken."""


class Terminated(SystemExit):
    """Raised in the main thread by the handler of a stop signal; exits with code 0.

    Being a ``SystemExit`` it unwinds ``with`` blocks (closing zenoh sessions) and is not caught
    by ``except Exception``.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(ExitCode.OK)
        self.signum = signum


STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGTERM, signal.SIGINT)
"""The signals that ask a node to stop (exit code 0)."""

_log = logging.getLogger("mpccsas.nodes.lifecycle")
# Signal dispositions are process-wide, so this state is too: whether a stop was requested, and
# the socket pair whose write end Python's C-level handler writes to (see wait_for_stop).
_stopping = False
_wakeup: tuple[socket.socket, socket.socket] | None = None


def _on_stop_signal(signum: int, _frame: FrameType | None) -> None:
    global _stopping
    if _stopping:
        # A second signal during shutdown must not raise inside the session's close, which
        # could leave zenoh half-closed and hang the exit; a supervisor escalates to SIGKILL.
        _log.warning("%s again while stopping; ignored", signal.Signals(signum).name)
        return
    _stopping = True
    _log.info("%s received; stopping", signal.Signals(signum).name)
    raise Terminated(signum)


def install_signal_handlers(signals: Iterable[signal.Signals] = STOP_SIGNALS) -> None:
    """Make each of ``signals`` raise :class:`Terminated` in the main thread (once).

    Also installs the wakeup fd :func:`wait_for_stop` blocks on. Must be called from the main
    thread (Python's rule for ``signal.signal``). Call it before opening the session so that a
    stop request at any later point unwinds the ``with`` block.
    """
    global _stopping, _wakeup
    _stopping = False
    for signum in signals:
        signal.signal(signum, _on_stop_signal)
    if _wakeup is None:
        reader, writer = socket.socketpair()
        writer.setblocking(False)  # set_wakeup_fd requires it; a full buffer just drops bytes
        signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
        _wakeup = (reader, writer)


def wait_for_stop() -> NoReturn:
    """Block the main thread until a stop signal raises :class:`Terminated` out of this call.

    Unlike ``signal.pause()`` it also wakes when the signal was delivered to another thread.

    Raises:
        Terminated: on SIGTERM/SIGINT (the only way it returns).
        RuntimeError: if :func:`install_signal_handlers` was not called first.
    """
    if _wakeup is None:
        raise RuntimeError("wait_for_stop() needs install_signal_handlers() first")
    reader = _wakeup[0]
    while True:
        # Returns when Python's C handler writes the signal number here (signal taken by another
        # thread: our handler runs right after, before the next call) or fails with EINTR (signal
        # taken by this thread: Python runs the handler, which raises, instead of retrying).
        reader.recv(64)


def ready(name: str, /, **info: Any) -> dict[str, Any]:
    """Print the readiness line ``READY {"node": name, "pid": ..., **info}`` and flush stdout.

    Call it once, when the node can serve (session open, subscriptions and tokens declared).
    Returns the dict printed.

    Raises:
        TypeError: if ``info`` is not JSON-serialisable or uses the reserved keys node/pid.
    """
    if "node" in info or "pid" in info:
        raise TypeError("ready(): 'node' and 'pid' are set by ready() itself")
    record: dict[str, Any] = {"node": name, "pid": os.getpid(), **info}
    line = READY_PREFIX + json.dumps(record, sort_keys=True, separators=(",", ":"))
    sys.stdout.write(line + "\n")
    sys.stdout.flush()
    return record


def event(name: str, /, **info: Any) -> None:
    """Print a machine-readable ``EVENT {"event": name, **info}`` line (after READY) and flush.

    Launchers read these: a node prints its rejection counters this way when it stops. A
    closed stdout (the launcher is gone) is not an error."""
    line = EVENT_PREFIX + json.dumps({"event": name, **info}, sort_keys=True, separators=(",", ":"))
    try:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()
    except (OSError, ValueError):
        pass


def parse_ready(line: str) -> dict[str, Any] | None:
    """Return the dict of a readiness line, or ``None`` if ``line`` is not one.

    Raises:
        ValueError: if the line has the prefix but its JSON is not an object.
    """
    if not line.startswith(READY_PREFIX):
        return None
    record = json.loads(line[len(READY_PREFIX) :])
    if not isinstance(record, dict):
        raise ValueError(f"readiness line does not hold a JSON object: {line!r}")
    return record


LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def setup_logging(level: str | int = "INFO", *, node: str) -> logging.Logger:
    """Send Python logging to stderr at ``level`` and return the logger ``mpccsas.nodes.<node>``.

    stdout is left for the readiness line and machine-readable output. Calling it again replaces
    the handler (idempotent), so tests and subcommands can call it freely.

    Raises:
        ConfigError: if ``level`` is not a level name or number.
    """
    if isinstance(level, str):
        name = level.upper()
        if name not in LOG_LEVELS:
            raise ConfigError(f"--log-level: must be one of {', '.join(LOG_LEVELS)}, got {level!r}")
        numeric = logging.getLevelName(name)
    else:
        numeric = level
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"%(asctime)s %(levelname)s {node}[%(process)d] %(name)s: %(message)s"))
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(numeric)
    return logging.getLogger(f"mpccsas.nodes.{node}")


def open_session(config: zenoh.Config) -> zenoh.Session:
    """``zenoh.open(config)``, with a failure to connect or to listen raised as a typed error.

    Use it as ``with open_session(config) as session:`` so the session closes however the block
    ends. The stop signals are blocked in the calling thread while zenoh starts its threads (on
    the first open in the process), so those threads never take them; a stop signal arriving
    meanwhile is handled as soon as this returns.

    Raises:
        CannotConnectError: zenoh could not reach any connect endpoint (within
            ``connect/timeout_ms``) or could not bind a listen endpoint.
    """
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise CannotConnectError(f"cannot open the zenoh session: {zenoh_reason(exc)}") from exc
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def run_node(body: Callable[[], int], *, log: logging.Logger) -> int:
    """Run a node's ``body`` and turn how it ended into an exit code.

    ``body`` returns an exit code; a stop signal (:class:`Terminated`) gives 0; a
    :class:`ConfigError` 2; a :class:`CannotConnectError` 3; any other exception is logged
    with its traceback and gives 1. Other ``SystemExit``\\ s pass through unchanged.
    """
    try:
        return int(body())
    except Terminated:
        return ExitCode.OK
    except ConfigError as exc:
        log.error("configuration error: %s", exc)
        return ExitCode.USAGE
    except CannotConnectError as exc:
        log.error("%s", exc)
        return ExitCode.CANNOT_CONNECT
    except Exception:
        log.exception("node failed")
        return ExitCode.FAILURE
