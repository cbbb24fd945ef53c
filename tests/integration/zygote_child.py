"""A tiny program the zygote tests fork (``python -m tests.integration.zygote_child MODE``).

Modes: ``exit N`` (READY, a stderr line, exit N); ``serve`` (READY, then wait for SIGTERM:
exit 0); ``stubborn`` (ignore SIGTERM, start a grandchild in its own group, READY, wait:
only SIGKILL of the group ends them); ``die`` (SIGKILL itself before READY). READY carries
what the tests check: argv, cwd, an environment variable, OS threads, a numpy draw.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import numpy as np

from nodes.net import lifecycle


def main(argv: list[str]) -> int:
    mode = argv[0]
    print(f"child {mode} pid {os.getpid()} says hello on stderr", file=sys.stderr, flush=True)
    if mode == "die":
        os.kill(os.getpid(), signal.SIGKILL)
    info = {"argv": argv, "cwd": os.getcwd(), "env": os.environ.get("ZYGOTE_TEST_VALUE"),
            "threads": len(os.listdir("/proc/self/task")), "draw": float(np.random.random()),
            "pgid": os.getpgid(0), "sid": os.getsid(0)}  # fmt: skip
    if mode == "exit":
        lifecycle.ready("child", **info)
        return int(argv[1])
    if mode == "stubborn":
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        grandchild = subprocess.Popen([sys.executable, "-c", "import signal\nsignal.pause()"])
        lifecycle.ready("child", grandchild=grandchild.pid, **info)
        signal.pause()
        return 1
    lifecycle.install_signal_handlers()
    lifecycle.ready("child", **info)
    lifecycle.wait_for_stop()


if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[1:]))
    except lifecycle.Terminated:
        sys.exit(0)
