"""The zygote: one pre-imported parent that forks a node process per request.

``python -m nodes.launch.zygote --fd N --preload MODULE ...`` imports the given modules once
(numpy, zenoh, PyNaCl and scipy come with them: 0.65-1.1 s of CPU per cold interpreter here),
then serves start requests on the Unix socket ``N`` (SOCK_SEQPACKET, one message per request)
until that socket closes. The launcher side is :mod:`nodes.launch.starter`.

A request is a JSON object ``{"argv": [python, "-m", module, *args], "env": {...}, "cwd": ...,
"name": ...}`` sent with two file descriptors: the child's stdout and stderr. The reply is
``{"pid": N}`` once the child leads its own session and process group, or ``{"error": why}``.

Why a double fork: the zygote forks an intermediate that forks the node and exits at once, so
the node is re-parented to the launcher (a child subreaper, see the starter). The launcher then
waits for it, reads its exit code and signals its group exactly as for a spawned child, and the
node outlives a zygote that dies.

What must not cross a fork (so the zygote never holds it): a zenoh session (a forked child hangs
in ``zenoh.open``; every node opens its own after the fork), threads (only the forking thread
survives; the zygote checks it has exactly one before every fork, and keeps OpenBLAS to one
thread, which otherwise starts a pool at ``import numpy``), random state (Python's ``random``
reseeds in the child by itself; numpy's legacy global state is reseeded here; the nodes draw
shares from ``os.urandom`` and PyNaCl reads the OS RNG, neither holds state in the process).
A forked node shows its own argv as its command line (written over the zygote's, which is
padded for it) and its id as its thread name. What the children do share: the interpreter's
startup settings (hash seed, ``PYTHON*``
variables read at start-up) are the zygote's.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import gc
import importlib
import json
import os
import runpy
import signal
import socket
import sys
import time
import traceback
import warnings
from pathlib import Path
from typing import Any

MAX_MESSAGE = 1 << 20
"""Largest request (argv and environment); SOCK_SEQPACKET keeps each one whole."""
THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""Thread pools that would start at import time; pinned to one thread before the imports."""
EXIT_INTERRUPTED = 130


class ZygoteError(Exception):
    """A request the zygote cannot serve (it replies with the reason and goes on)."""


def thread_count() -> int:
    """OS threads of this process (Python's own count misses threads started by C libraries)."""
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return 1  # not Linux: the starter does not use a zygote there


def module_of(argv: list[str]) -> tuple[str, list[str]]:
    """``[python, "-m", module, *args]`` -> ``(module, args)``.

    Raises:
        ZygoteError: ``argv`` does not run a module with this interpreter.
    """
    if len(argv) < 3 or argv[1] != "-m" or os.path.realpath(argv[0]) != os.path.realpath(sys.executable):
        raise ZygoteError(f"not '{sys.executable} -m MODULE ...': {argv[:3]}")
    return argv[2], argv[3:]


def run_module(module: str, args: list[str]) -> int:
    """Run ``module`` as ``python -m module *args`` would, in this process; its exit code."""
    sys.argv = ["", *args]
    try:
        with warnings.catch_warnings():
            # runpy warns that the module was imported before: the preload did it on purpose
            # (its code runs again as __main__; what it imports is already loaded).
            warnings.filterwarnings("ignore", "'.*' found in sys.modules", RuntimeWarning)
            runpy.run_module(module, run_name="__main__", alter_sys=True)
    except SystemExit as exc:
        if exc.code is None:
            return 0
        if isinstance(exc.code, int):
            return exc.code
        print(exc.code, file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    return 0


ARGV_ROOM = 4096
"""Bytes of padding in the zygote's own command line, so a forked node can write its argv there."""


def set_cmdline(argv: list[str]) -> bool:
    """Show ``argv`` as this process's command line (``/proc/self/cmdline``, what ``ps`` and
    the tests' process scans read), as setproctitle does: the kernel shows the memory the
    original argv was in, which Python no longer reads. Cut to fit; whether it worked."""
    try:
        stat = Path("/proc/self/stat").read_text()
        fields = stat[stat.rindex(")") + 2 :].split()
        start, end = int(fields[45]), int(fields[46])  # arg_start, arg_end (fields 48, 49)
    except (OSError, ValueError, IndexError):
        return False
    room = end - start
    if room <= 1:
        return False
    data = b"\0".join(a.encode(errors="replace") for a in argv)[: room - 1]
    ctypes.memmove(start, data.ljust(room, b"\0"), room)  # ends in NUL: nothing is read past it
    return True


def _child(request: dict[str, Any], fds: list[int], sync_w: int, sock: socket.socket) -> None:
    """The forked node: own session and group, its stdio, its environment; never returns."""
    code = 1
    try:
        os.setsid()  # own session and process group, as subprocess's start_new_session
        sock.close()  # the zygote's channel is not the node's business
        devnull = os.open(os.devnull, os.O_RDONLY)
        os.dup2(devnull, 0)
        os.dup2(fds[0], 1)
        os.dup2(fds[1], 2)
        for fd in {devnull, *fds} - {0, 1, 2}:
            os.close(fd)
        set_cmdline(list(request["argv"]))  # before the launcher learns the pid: scans see the node
        os.write(sync_w, str(os.getpid()).encode())  # the group exists: the launcher may signal it
        os.close(sync_w)
        signal.pthread_sigmask(signal.SIG_SETMASK, set())
        os.environ.clear()
        os.environ.update(request["env"])
        os.chdir(request["cwd"])
        with contextlib.suppress(OSError):
            Path("/proc/self/comm").write_text(str(request.get("name", "node"))[:15])
        numpy = sys.modules.get("numpy")
        if numpy is not None:
            numpy.random.seed()  # the legacy global state would otherwise be the zygote's
        gc.unfreeze()
        module, args = module_of(list(request["argv"]))
        code = run_module(module, args)
    except BaseException:  # the child must end here, whatever happens, never in the zygote's loop
        with contextlib.suppress(Exception):
            traceback.print_exc()
    finally:
        with contextlib.suppress(Exception):
            import atexit

            atexit._run_exitfuncs()  # what a normal interpreter exit would run (logging's flush)
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        os._exit(code & 0xFF)


def fork_node(request: dict[str, Any], fds: list[int], sock: socket.socket) -> int:
    """Fork a node for ``request`` (double fork, see the module docstring); its pid, once it
    leads its own process group.

    Raises:
        ZygoteError: more than one thread here (a fork would copy a held lock), or the child
            did not get as far as its own session.
    """
    if len(fds) != 2:
        raise ZygoteError(f"a request needs 2 descriptors (stdout, stderr), got {len(fds)}")
    module_of(list(request["argv"]))  # refuse what the child could not run before forking
    threads = thread_count()
    if threads != 1:
        raise ZygoteError(f"the zygote has {threads} threads; a fork copies only one")
    sys.stdout.flush()
    sys.stderr.flush()
    sync_r, sync_w = os.pipe()
    middle = os.fork()
    if middle == 0:
        try:
            os.close(sync_r)
            if os.fork() == 0:
                _child(request, fds, sync_w, sock)
        finally:
            os._exit(0)  # orphans the node: it is re-parented to the launcher (subreaper)
    os.close(sync_w)
    os.waitpid(middle, 0)  # once reaped, the node's parent is the launcher
    chunks = []
    while chunk := os.read(sync_r, 64):
        chunks.append(chunk)
    os.close(sync_r)
    pid = b"".join(chunks)
    if not pid.isdigit():
        raise ZygoteError("the child died before it had its own process group")
    return int(pid)


def serve(sock: socket.socket) -> None:
    """Answer start requests until the launcher closes its end."""
    while True:
        try:
            data, fds, _flags, _addr = socket.recv_fds(sock, MAX_MESSAGE, 2)
        except ConnectionResetError:
            return
        if not data:
            for fd in fds:
                os.close(fd)
            return
        try:
            reply: dict[str, Any] = {"pid": fork_node(json.loads(data), fds, sock)}
        except (ZygoteError, ValueError, KeyError, TypeError, OSError) as exc:
            reply = {"error": f"{type(exc).__name__}: {exc}"}
        finally:
            for fd in fds:
                os.close(fd)
        sock.send(json.dumps(reply).encode())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nodes.launch.zygote")
    parser.add_argument("--fd", type=int, required=True, help="the launcher's SOCK_SEQPACKET socket")
    parser.add_argument("--preload", action="append", default=[], metavar="MODULE", help="import once (repeatable)")
    parser.add_argument("--label", default="", help="what this zygote serves (shown in process listings)")
    parser.add_argument("--room", default="", help="padding: room for a forked node's command line")
    args = parser.parse_args(argv)
    sock = socket.socket(fileno=args.fd)
    for name in THREAD_ENV:
        os.environ.setdefault(name, "1")
    t0 = time.monotonic()
    try:
        for module in args.preload:
            importlib.import_module(module)
    except Exception as exc:  # a broken import: the launcher falls back to spawning
        sock.send(json.dumps({"error": f"cannot import: {type(exc).__name__}: {exc}"}).encode())
        return 2
    gc.collect()
    gc.freeze()  # the children's collector leaves the zygote's objects (and their pages) alone
    threads = thread_count()
    if threads != 1:
        sock.send(json.dumps({"error": f"{threads} threads after the imports; refusing to fork"}).encode())
        return 2
    sock.send(json.dumps({"ready": True, "pid": os.getpid(), "import_s": round(time.monotonic() - t0, 3)}).encode())
    serve(sock)
    return 0


if __name__ == "__main__":
    sys.exit(main())
