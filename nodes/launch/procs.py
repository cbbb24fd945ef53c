"""Child processes of the launcher: spawn in their own process group, wait for the ready line,
stop the whole group (SIGTERM, then SIGKILL).

Each child's stdout is read by a thread (so the launcher can wait on the READY line without
sleeping) and its stderr goes to a log file or, if none is given, to an in-memory tail.
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any, Protocol

from mpccsas.errors import MpccsasError
from nodes.net.lifecycle import EVENT_PREFIX, READY_PREFIX, ExitCode, parse_ready

REPO_ROOT = Path(__file__).resolve().parents[2]
_STDERR_TAIL_LINES = 400


class ProcError(AssertionError):
    """A child did not do what the test waited for (exited, or timed out); says which and why.

    An ``AssertionError`` so pytest reports it as a test failure with the child's stderr tail.
    """


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that was free a moment ago (bound to port 0, then released).

    Another process may take it before the caller binds it; callers that start a listener on it
    should treat "address in use" (exit code 3 for nodes) as a reason to retry with a new port.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        port: int = sock.getsockname()[1]
        return port


def python_argv(module: str, *args: str) -> list[str]:
    """``[sys.executable, "-m", module, *args]``: how tests run a node module."""
    return [sys.executable, "-m", module, *args]


class ChildHandle(Protocol):
    """What :class:`Proc` needs of a child: ``subprocess.Popen``'s interface, which
    :class:`nodes.launch.starter.ForkedChild` (a node forked by the zygote) has too."""

    @property
    def pid(self) -> int: ...
    @property
    def stdout(self) -> IO[str] | None: ...
    @property
    def stderr(self) -> IO[str] | None: ...
    def poll(self) -> int | None: ...
    def wait(self, timeout: float | None = None) -> int: ...
    def send_signal(self, sig: int, /) -> None: ...


class Proc:
    """One child process (spawned, or forked by the zygote) and what it printed. Create with
    :func:`spawn` or :meth:`nodes.launch.starter.Starter.spawn`."""

    def __init__(self, argv: Sequence[str], name: str, popen: ChildHandle, stderr_path: Path | None = None) -> None:
        self.argv = list(argv)
        self.name = name
        self.popen = popen
        self.pgid = popen.pid  # start_new_session makes the child its own group leader
        self._cond = threading.Condition()
        self._stdout: list[str] = []
        self._stdout_closed = False
        self._cursor = 0
        self._stderr: collections.deque[str] = collections.deque(maxlen=_STDERR_TAIL_LINES)
        self.stderr_path = stderr_path
        assert popen.stdout is not None
        self._readers = [
            threading.Thread(target=self._read_stdout, args=(popen.stdout,), name=f"{name}-out", daemon=True)
        ]
        if popen.stderr is not None:
            self._readers.append(
                threading.Thread(target=self._read_stderr, args=(popen.stderr,), name=f"{name}-err", daemon=True)
            )
        for reader in self._readers:
            reader.start()

    def __repr__(self) -> str:
        return f"Proc({self.name!r}, pid={self.pid}, returncode={self.popen.poll()})"

    @property
    def pid(self) -> int:
        """The child's pid (also its process-group id)."""
        return self.popen.pid

    @property
    def returncode(self) -> int | None:
        """The exit code once the child has been reaped, else ``None`` (negative: killed)."""
        return self.popen.poll()

    def _read_stdout(self, stream: IO[str]) -> None:
        for line in stream:
            with self._cond:
                self._stdout.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._stdout_closed = True
            self._cond.notify_all()

    def _read_stderr(self, stream: IO[str]) -> None:
        for line in stream:
            with self._cond:
                self._stderr.append(line.rstrip("\n"))

    def send_line(self, line: str) -> None:
        """Write one line to the child's stdin (spawned with ``stdin=True``)."""
        stream = getattr(self.popen, "stdin", None)
        if stream is None:
            raise ProcError(f"{self.name}: spawned without a stdin pipe")
        stream.write(line + "\n")
        stream.flush()

    def stdout_lines(self) -> list[str]:
        """Every stdout line received so far (newline stripped)."""
        with self._cond:
            return list(self._stdout)

    def stderr_tail(self, lines: int = 40) -> str:
        """The last ``lines`` lines of the child's stderr, joined."""
        if self.stderr_path is not None:
            with contextlib.suppress(OSError):
                return "\n".join(self.stderr_path.read_text(errors="replace").splitlines()[-lines:])
            return ""
        with self._cond:
            return "\n".join(list(self._stderr)[-lines:])

    def wait_line(self, match: str | Callable[[str], bool], timeout: float) -> str:
        """Wait for the next stdout line that matches and return it.

        ``match`` is a prefix or a predicate. Lines are consumed in order: each call starts
        after the line the previous call returned, so successive calls see successive matches.

        Raises:
            ProcError: the child closed stdout (exited) or ``timeout`` seconds passed first.
        """
        matches = (lambda line: line.startswith(match)) if isinstance(match, str) else match
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                while self._cursor < len(self._stdout):
                    line = self._stdout[self._cursor]
                    self._cursor += 1
                    if matches(line):
                        return line
                if self._stdout_closed:
                    break
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise self._error(f"no matching line within {timeout:.1f} s")
                self._cond.wait(remaining)
        # stdout closed: the child is exiting; reap it (briefly) to report its exit code.
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.popen.wait(timeout=max(0.0, min(2.0, deadline - time.monotonic())))
        self._readers[-1].join(timeout=1.0)  # the stderr tail is the useful part of the error
        raise self._error("closed stdout before printing a matching line")

    def wait_ready(self, timeout: float = 15.0) -> dict[str, Any]:
        """Wait for the child's ``READY {json}`` line and return the parsed dict.

        Raises:
            ProcError: as :meth:`wait_line`.
        """
        line = self.wait_line(READY_PREFIX, timeout)
        record = parse_ready(line)
        assert record is not None
        return record

    def wait_event(self, event: str, timeout: float, **fields: Any) -> dict[str, Any]:
        """Wait for the probe's next ``EVENT`` line with ``event`` and the given field values.

        Raises:
            ProcError: as :meth:`wait_line`.
        """

        def matches(line: str) -> bool:
            if not line.startswith(EVENT_PREFIX):
                return False
            record = json.loads(line[len(EVENT_PREFIX) :])
            return bool(record.get("event") == event and all(record.get(k) == v for k, v in fields.items()))

        line = self.wait_line(matches, timeout)
        record: dict[str, Any] = json.loads(line[len(EVENT_PREFIX) :])
        return record

    def wait(self, timeout: float) -> int:
        """Wait for the child to exit and return its exit code (its output is then complete).

        Raises:
            ProcError: if it is still running after ``timeout`` seconds.
        """
        try:
            code = self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise self._error(f"still running after {timeout:.1f} s") from None
        # Let the readers reach EOF so stdout_lines()/stderr_tail() hold everything it printed.
        for reader in self._readers:
            reader.join(timeout=2.0)
        return code

    def send_signal(self, signum: int) -> None:
        """Send ``signum`` to the child process only (not its group); no-op once reaped."""
        if self.popen.poll() is None:
            self.popen.send_signal(signum)

    def terminate(self) -> None:
        """SIGTERM the child's whole group without waiting; :meth:`stop` reaps it later."""
        if self.popen.poll() is None:
            _signal_group(self.pgid, signal.SIGTERM)

    def kill(self) -> None:
        """SIGKILL the child process only, as a crash would; see :meth:`stop` for a clean stop."""
        self.send_signal(signal.SIGKILL)

    def group_members(self) -> list[int]:
        """Pids of the running (not zombie) processes of the child's process group.

        Zombies are left out: an orphaned group member that was killed stays a zombie until
        init reaps it, and some container inits are slow to do so.
        """
        return _group_members(self.pgid)

    def group_alive(self) -> bool:
        """Whether any process of the child's group is still running (see :meth:`group_members`)."""
        return bool(self.group_members())

    def stop(self, timeout: float = 5.0) -> int:
        """Stop the whole process group: SIGTERM, wait ``timeout`` s, then SIGKILL; return code.

        Safe to call twice and on a child that already exited. After it returns the leader is
        reaped and every other member of the group has been sent SIGKILL.
        """
        if self.popen.poll() is None:
            _signal_group(self.pgid, signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.popen.wait(timeout=timeout)
        # Group members other than the leader (a node's own children) get no second chance.
        _signal_group(self.pgid, signal.SIGKILL)
        code = self.popen.wait()
        for reader in self._readers:
            reader.join(timeout=timeout)
        return code

    def _error(self, what: str) -> ProcError:
        code = self.popen.poll()
        status = "running" if code is None else f"exit code {code}"
        return ProcError(
            f"{self.name} (pid {self.pid}, {status}): {what}\n"
            f"argv: {' '.join(self.argv)}\n"
            f"--- stdout (last 10 lines) ---\n" + "\n".join(self.stdout_lines()[-10:]) + "\n"
            f"--- stderr (last 40 lines) ---\n{self.stderr_tail()}"
        )


def _group_members(pgid: int) -> list[int]:
    proc = Path("/proc")
    if not proc.is_dir():  # not Linux: fall back to "does the group exist at all"
        try:
            os.killpg(pgid, 0)
        except (ProcessLookupError, PermissionError):
            return []
        return [pgid]
    members = []
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:  # exited while we looked
            continue
        # Fields after "pid (comm)": state ppid pgrp ...; comm may hold spaces and parentheses.
        fields = stat[stat.rindex(")") + 2 :].split()
        if int(fields[2]) == pgid and fields[0] != "Z":
            members.append(int(entry.name))
    return members


def _signal_group(pgid: int, signum: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, signum)


def child_environment(env: dict[str, str] | None = None) -> dict[str, str]:
    """A child's environment: this process's, the repository root on ``PYTHONPATH``,
    ``PYTHONUNBUFFERED=1`` (children print line by line), then ``env`` over it."""
    child_env = dict(os.environ)
    child_env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    child_env["PYTHONUNBUFFERED"] = "1"
    child_env.update(env or {})
    return child_env


def spawn(
    argv: Sequence[str],
    name: str,
    env: dict[str, str] | None = None,
    *,
    cwd: Path | None = None,
    stderr_path: Path | None = None,
    stdin: bool = False,
) -> Proc:
    """Start ``argv`` as a child in its own process group, its output read by threads.

    ``env`` adds to (and overrides) this process's environment; the repository root is put on
    ``PYTHONPATH`` and ``PYTHONUNBUFFERED=1`` is set so that children print line by line. stdin
    is ``/dev/null`` (with ``stdin``: a pipe, see :meth:`Proc.send_line`). With ``stderr_path``
    the child's stderr is appended to that file. The child runs in ``cwd``, by default the
    caller's working directory: the relative paths a launcher passes on (``--config
    configs/...``) mean what they meant to its user, also after a non-editable install, where
    the package's folder is site-packages.
    """
    child_env = child_environment(env)
    err: Any = subprocess.PIPE
    if stderr_path is not None:
        stderr_path.parent.mkdir(parents=True, exist_ok=True)
        err = stderr_path.open("a")
    popen = subprocess.Popen(
        list(argv),
        stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=err,
        text=True,
        bufsize=1,
        cwd=cwd,
        env=child_env,
        start_new_session=True,
    )
    if stderr_path is not None:
        err.close()  # the child holds its own descriptor
    return Proc(argv, name, popen, stderr_path)


class ProcSet:
    """The children of one test: spawn through it, and :meth:`stop_all` at teardown."""

    def __init__(self) -> None:
        self._procs: list[Proc] = []

    def spawn(self, argv: Sequence[str], name: str, env: dict[str, str] | None = None, *, stdin: bool = False) -> Proc:
        """:func:`spawn` and remember the child."""
        proc = spawn(argv, name, env, stdin=stdin)
        self._procs.append(proc)
        return proc

    def __iter__(self) -> Iterator[Proc]:
        return iter(list(self._procs))

    def stop_all(self, timeout: float = 5.0) -> dict[str, int]:
        """Stop every child (newest first, so clients go before their router); name -> code."""
        codes: dict[str, int] = {}
        for proc in reversed(self._procs):
            codes[proc.name] = proc.stop(timeout)
        return codes


# --- probe: a tiny zenoh client the tests drive -------------------------------------------------


EMBEDDED_ATTEMPTS = 3
EMBEDDED_READY_S = 30.0


class RouterStartError(MpccsasError):
    """An embedded router did not become ready."""


@contextlib.contextmanager
def embedded_router(log_dir: Path, *, name: str = "router", connect: Sequence[str] = ()) -> Iterator[tuple[str, Proc]]:
    """Run a router as a child on a free port of 127.0.0.1; yield ``(endpoint, proc)``; stop it.

    The one way the demo and the benchmarks start their own router; with ``connect`` it meshes
    with the routers there (a corridor's zone k connects to zone k-1). A port found free can be
    taken before the router binds it, so a router that exits with "cannot listen" is retried on
    a fresh port. Raises RouterStartError if no attempt becomes ready.
    """
    for attempt in range(EMBEDDED_ATTEMPTS):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        argv = [sys.executable, "-m", "nodes.cli", "router", "--listen", endpoint, "--log-level", "WARNING"]
        for peer in connect:
            argv += ["--connect", peer]
        proc = spawn(argv, f"{name}-{attempt}", stderr_path=log_dir / f"{name}.log")
        try:
            proc.wait_ready(EMBEDDED_READY_S)
        except ProcError as exc:
            if proc.stop() == ExitCode.CANNOT_CONNECT:
                continue
            raise RouterStartError(f"the router did not start: {exc}") from exc
        except BaseException:
            proc.stop()
            raise
        try:
            yield endpoint, proc
        finally:
            proc.stop()
        return
    raise RouterStartError(f"no free port for the router after {EMBEDDED_ATTEMPTS} attempts")
