"""How launchers start node processes: forked from a zygote when they can, spawned otherwise.

A fresh interpreter costs 0.65-1.1 s of CPU importing numpy, zenoh, PyNaCl and scipy, so on two
cores 122 of them need ~45 s. :class:`Starter` runs one pre-imported parent
(:mod:`nodes.launch.zygote`, itself a fresh interpreter that never opens a zenoh session) and
asks it to fork each node: the imports are paid once, a start costs a few milliseconds.

What a forked node looks like to the launcher is what a spawned one looks like: a
:class:`~nodes.launch.procs.Proc` whose handle (:class:`ForkedChild`) has Popen's interface. It
is this process's own child (this process is made a child subreaper, and the zygote forks twice,
so the node is re-parented here), in its own session and process group, with its stdout read
for the READY line, its stderr in its log file, its exit code, and SIGTERM then SIGKILL of its
group to stop it. It outlives the zygote.

Falling back: where the zygote cannot run (not Linux, no subreaper), fails to start or import,
dies, hangs, or refuses a request, the node is spawned as before and one warning is logged;
after the zygote is gone every later start is a spawn. Never a traceback.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

from nodes.launch.procs import REPO_ROOT, Proc, child_environment, spawn
from nodes.launch.zygote import ARGV_ROOM

ZYGOTE_MODULE = "nodes.launch.zygote"
NODE_MODULES = (
    "nodes.cli",
    "nodes.roles.vehicle",
    "nodes.roles.base",
    "nodes.roles.dummy",
    "nodes.sumo.emission_tables",
)
"""What the fleet's zygote imports: every node kind the launchers start per car or zone (and the
SUMO emission tables the demo's vehicles read their cost curves from)."""
READY_TIMEOUT_S = 60.0
"""How long the zygote may take to import (a loaded machine: several seconds)."""
REPLY_TIMEOUT_S = 10.0
"""How long one fork may take before the zygote is considered hung."""
PR_SET_CHILD_SUBREAPER = 36
METHODS = ("zygote", "spawn")

_log = logging.getLogger("mpccsas.nodes.starter")


class ZygoteUnavailable(Exception):
    """The zygote cannot serve this request (the caller spawns instead); says why."""


def become_subreaper() -> bool:
    """Make this process the parent of its orphaned descendants (Linux ``prctl``); whether it
    worked. Process-wide and permanent: forked nodes are then waited for here."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return bool(libc.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) == 0)
    except (OSError, AttributeError):
        return False


class ForkedChild:
    """A node forked by the zygote, re-parented to this process: Popen's interface as
    :class:`~nodes.launch.procs.Proc` uses it (pid, stdout, stderr, poll, wait, send_signal)."""

    def __init__(self, pid: int, argv: Sequence[str], stdout: IO[str], stderr: IO[str] | None) -> None:
        self.pid = pid
        self.args = list(argv)
        self.stdout: IO[str] | None = stdout
        self.stderr = stderr
        self.returncode: int | None = None
        self._lock = threading.Lock()  # one waitpid at a time, so no thread loses the status
        self._pidfd: int | None = None
        with contextlib.suppress(OSError, AttributeError):
            self._pidfd = os.pidfd_open(pid)

    def poll(self) -> int | None:
        """The exit code (negative: the signal that killed it) once it has exited, else None."""
        with self._lock:
            if self.returncode is not None:
                return self.returncode
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # not ours after all: should not happen with a subreaper
                return self._gone()
            if pid == 0:
                return None
            self.returncode = os.waitstatus_to_exitcode(status)
            self._close_pidfd()
            return self.returncode

    def _gone(self) -> int | None:
        if self._pidfd is not None and not select.select([self._pidfd], [], [], 0)[0]:
            return None  # still running, we just cannot reap it
        self.returncode = -signal.SIGKILL  # its status went to someone else: report a crash
        self._close_pidfd()
        return self.returncode

    def _close_pidfd(self) -> None:
        if self._pidfd is not None:
            os.close(self._pidfd)
            self._pidfd = None

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the exit; raises ``subprocess.TimeoutExpired`` as Popen does."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            code = self.poll()
            if code is not None:
                return code
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            pidfd = self._pidfd
            if pidfd is not None:
                with contextlib.suppress(OSError, ValueError):  # closed meanwhile by poll()
                    select.select([pidfd], [], [], remaining)  # readable once it has exited
            else:
                time.sleep(0.02 if remaining is None else min(0.02, remaining))

    def send_signal(self, signum: int) -> None:
        """Signal the process (not its group); nothing once it has been reaped."""
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signum)


class Starter:
    """Starts node processes for a launcher; :meth:`close` when done (idempotent).

    ``method`` is ``"zygote"`` (fork from a pre-imported parent, spawn if that fails) or
    ``"spawn"`` (always a fresh interpreter). The zygote is started at once, without waiting:
    it imports while the launcher does other work; the first :meth:`spawn` waits for it.
    """

    def __init__(self, log_path: Path, *, method: str = "zygote", preload: Sequence[str] = NODE_MODULES,
                 label: str = "", env: dict[str, str] | None = None) -> None:  # fmt: skip
        if method not in METHODS:
            raise ValueError(f"start method must be one of {METHODS}, got {method!r}")
        self.method = method
        self.forked = 0
        self.spawned = 0
        self.zygote_pid: int | None = None
        self._lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._zygote: subprocess.Popen[bytes] | None = None
        self._ready = False
        if method == "zygote":
            try:
                self._start_zygote(log_path, preload, label, env or {})
            except (OSError, ZygoteUnavailable) as exc:
                self._give_up(f"cannot start the zygote ({exc})")

    def _start_zygote(self, log_path: Path, preload: Sequence[str], label: str, env: dict[str, str]) -> None:
        if not become_subreaper():
            raise ZygoteUnavailable("this process cannot become a child subreaper")
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        argv = [sys.executable, "-m", ZYGOTE_MODULE, "--fd", str(theirs.fileno()), "--label", label,
                "--room", " " * ARGV_ROOM]  # fmt: skip
        for module in preload:
            argv += ["--preload", module]
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with log_path.open("a") as err:
            self._zygote = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err, cwd=REPO_ROOT,
                env=child_environment(env), pass_fds=(theirs.fileno(),), start_new_session=True,
            )  # fmt: skip
        theirs.close()
        self._sock = ours

    def _give_up(self, why: str) -> None:
        """Stop using the zygote (kill it if it still runs); later starts spawn."""
        _log.warning("%s; starting node processes as fresh interpreters instead", why)
        self._close_zygote(kill=True)

    def _await_ready(self) -> None:
        assert self._sock is not None
        reply = self._recv(READY_TIMEOUT_S, "to import")
        if not reply.get("ready"):
            raise ZygoteUnavailable(f"the zygote failed: {reply.get('error', reply)}")
        self.zygote_pid = int(reply["pid"])
        self._ready = True
        _log.info("zygote %d ready (imports took %.2f s)", self.zygote_pid, reply.get("import_s", 0.0))

    def _recv(self, timeout: float, what: str) -> dict[str, Any]:
        assert self._sock is not None
        if not select.select([self._sock], [], [], timeout)[0]:
            raise ZygoteUnavailable(f"the zygote took more than {timeout:.0f} s {what}")
        data = self._sock.recv(65536)
        if not data:
            raise ZygoteUnavailable(f"the zygote exited (code {self._zygote.poll() if self._zygote else None})")
        reply: dict[str, Any] = json.loads(data)
        return reply

    @property
    def using_zygote(self) -> bool:
        """Whether starts still go to the zygote (False once it failed, or with ``spawn``)."""
        return self._sock is not None

    def spawn(
        self,
        argv: Sequence[str],
        name: str,
        env: dict[str, str] | None = None,
        *,
        cwd: Path | None = None,
        stderr_path: Path | None = None,
    ) -> Proc:
        """Start ``argv`` as :func:`nodes.launch.procs.spawn` would (same environment, own process
        group, stdout read for READY, stderr to ``stderr_path`` or a tail); forked from the
        zygote when ``argv`` is ``[sys.executable, "-m", module, ...]`` and the zygote serves
        (any other command is spawned, the zygote kept for the next)."""
        forkable = len(argv) >= 3 and argv[0] == sys.executable and argv[1] == "-m"
        with self._lock:
            if self._sock is not None and forkable:
                try:
                    proc = self._fork(list(argv), name, env, cwd, stderr_path)
                    self.forked += 1
                    return proc
                except ZygoteUnavailable as exc:
                    self._give_up(str(exc))
                except OSError as exc:
                    self._give_up(f"the zygote's channel failed ({exc})")
            self.spawned += 1
        return spawn(argv, name, env, cwd=cwd, stderr_path=stderr_path)

    def _fork(self, argv: list[str], name: str, env: dict[str, str] | None, cwd: Path | None,
              stderr_path: Path | None) -> Proc:  # fmt: skip
        assert self._sock is not None
        if not self._ready:
            self._await_ready()
        out_r, out_w = os.pipe()
        if stderr_path is not None:
            stderr_path.parent.mkdir(parents=True, exist_ok=True)
            err_r, err_w = None, os.open(stderr_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        else:
            err_r, err_w = os.pipe()
        try:
            # The caller's working directory by default, as spawn (relative --config paths).
            where = cwd if cwd is not None else Path.cwd()
            request = {"argv": argv, "env": child_environment(env), "cwd": str(where), "name": name}
            socket.send_fds(self._sock, [json.dumps(request).encode()], [out_w, err_w])
        except BaseException:
            for fd in (out_r, err_r):
                if fd is not None:
                    os.close(fd)
            raise
        finally:
            os.close(out_w)  # the child holds its own copies
            os.close(err_w)
        try:
            reply = self._recv(REPLY_TIMEOUT_S, f"to fork {name}")
            if "pid" not in reply:
                raise ZygoteUnavailable(f"the zygote refused {name}: {reply.get('error', reply)}")
        except BaseException:
            for fd in (out_r, err_r):
                if fd is not None:
                    os.close(fd)
            raise
        stdout = open(out_r, encoding="utf-8", errors="replace")  # noqa: SIM115 (Proc's reader closes it)
        stderr = None if err_r is None else open(err_r, encoding="utf-8", errors="replace")  # noqa: SIM115
        child = ForkedChild(int(reply["pid"]), argv, stdout, stderr)
        return Proc(argv, name, child, stderr_path)

    def _close_zygote(self, *, kill: bool) -> None:
        sock, zygote = self._sock, self._zygote
        self._sock, self._zygote, self._ready = None, None, False
        if sock is not None:
            sock.close()  # the zygote exits on EOF
        if zygote is not None:
            if kill:
                zygote.kill()
            try:
                zygote.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                zygote.kill()
                zygote.wait()

    def close(self) -> None:
        """Stop the zygote (its nodes keep running: the launcher stops them). Safe twice."""
        with self._lock:
            self._close_zygote(kill=False)
