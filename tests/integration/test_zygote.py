"""The zygote start path (nodes/launch/starter.py, nodes/launch/zygote.py) with real processes.

A forked child must look to the launcher exactly like a spawned one: READY on stdout, stderr in
its log, its exit code, its own session and process group, SIGTERM then SIGKILL of the group,
death before READY reported; and when the zygote cannot serve (it died, cannot import, has a
thread) the starter spawns instead, with a warning and no traceback. No zenoh here.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from nodes.launch.procs import Proc, ProcError
from nodes.launch.starter import ForkedChild, Starter

pytestmark = pytest.mark.integration

CHILD = "tests.integration.zygote_child"
READY_S = 30.0


def argv(*args: str) -> list[str]:
    return [sys.executable, "-m", CHILD, *args]


class Children:
    """A starter and everything it started; :meth:`close` stops them all (teardown)."""

    def __init__(self, tmp: Path, preload: tuple[str, ...] = (CHILD,)) -> None:
        self.tmp = tmp
        self.starter = Starter(tmp / "zygote.log", preload=preload, label=str(tmp))
        self.procs: list[Proc] = []

    def start(self, *args: str, name: str = "child", log: bool = True, env: dict[str, str] | None = None) -> Proc:
        stderr_path = self.tmp / f"{name}.log" if log else None
        proc = self.starter.spawn(argv(*args), name, env, cwd=self.tmp, stderr_path=stderr_path)
        self.procs.append(proc)
        return proc

    def close(self) -> None:
        for proc in self.procs:
            proc.stop(timeout=2.0)
        self.starter.close()


@pytest.fixture
def children(tmp_path: Path) -> Iterator[Children]:
    kids = Children(tmp_path)
    try:
        yield kids
    finally:
        kids.close()


def test_forked_child_ready_log_exit_code(children: Children) -> None:
    proc = children.start("exit", "7", env={"ZYGOTE_TEST_VALUE": "forty-two"})
    assert isinstance(proc.popen, ForkedChild), "the zygote did not serve this start"
    ready = proc.wait_ready(READY_S)
    assert ready["pid"] == proc.pid != children.starter.zygote_pid
    assert ready["argv"] == ["exit", "7"]
    assert ready["cwd"] == str(children.tmp)
    assert ready["env"] == "forty-two"
    assert ready["threads"] == 1
    assert ready["pgid"] == ready["sid"] == proc.pid  # its own session and process group
    assert proc.wait(10.0) == 7
    assert "says hello on stderr" in (children.tmp / "child.log").read_text()
    assert children.starter.forked == 1 and children.starter.spawned == 0


def test_stderr_tail_without_a_log_file(children: Children) -> None:
    proc = children.start("exit", "0", log=False)
    proc.wait_ready(READY_S)
    assert proc.wait(10.0) == 0
    assert "says hello on stderr" in proc.stderr_tail()


def test_children_draw_different_randomness(children: Children) -> None:
    first, second = children.start("exit", "0", name="a"), children.start("exit", "0", name="b")
    assert first.wait_ready(READY_S)["draw"] != second.wait_ready(READY_S)["draw"]


def test_sigterm_stops_a_forked_node(children: Children) -> None:
    proc = children.start("serve")
    proc.wait_ready(READY_S)
    assert proc.returncode is None
    # Its command line is its own argv (what ps and the tests' process scans read), not the zygote's.
    shown = [a for a in Path(f"/proc/{proc.pid}/cmdline").read_bytes().split(b"\0") if a]
    assert shown == [a.encode() for a in argv("serve")]
    assert proc.stop(timeout=10.0) == 0
    assert not proc.group_alive()


def test_group_sigkill_after_an_ignored_sigterm(children: Children) -> None:
    proc = children.start("stubborn")
    grandchild = proc.wait_ready(READY_S)["grandchild"]
    assert set(proc.group_members()) == {proc.pid, grandchild}
    assert proc.stop(timeout=0.5) == -signal.SIGKILL
    assert not proc.group_alive()


def test_child_killed_before_ready_is_reported(children: Children) -> None:
    proc = children.start("die")
    with pytest.raises(ProcError, match="closed stdout before printing a matching line"):
        proc.wait_ready(READY_S)
    assert proc.wait(10.0) == -signal.SIGKILL
    assert "says hello on stderr" in (children.tmp / "child.log").read_text()


def test_forked_node_outlives_the_zygote_and_later_starts_spawn(
    children: Children, caplog: pytest.LogCaptureFixture
) -> None:
    first = children.start("serve", name="first")
    first.wait_ready(READY_S)
    zygote = children.starter.zygote_pid
    assert zygote is not None
    os.kill(zygote, signal.SIGKILL)
    with caplog.at_level(logging.WARNING, logger="mpccsas.nodes.starter"):
        second = children.start("exit", "5", name="second")
    assert not isinstance(second.popen, ForkedChild)
    assert second.wait_ready(READY_S)["argv"] == ["exit", "5"]
    assert second.wait(10.0) == 5
    assert "fresh interpreters instead" in caplog.text
    assert not children.starter.using_zygote
    # The forked node is still the launcher's child: it runs, and stops with its exit code.
    assert first.returncode is None
    assert first.stop(timeout=10.0) == 0


@pytest.mark.parametrize("preload", ["tests.integration.no_such_module", "tests.integration.zygote_threads"])
def test_a_zygote_that_cannot_serve_falls_back_to_spawn(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, preload: str
) -> None:
    kids = Children(tmp_path, preload=(preload,))
    try:
        with caplog.at_level(logging.WARNING, logger="mpccsas.nodes.starter"):
            proc = kids.start("exit", "0")
        assert proc.wait_ready(READY_S)["argv"] == ["exit", "0"]
        assert proc.wait(10.0) == 0
        assert kids.starter.spawned == 1 and kids.starter.forked == 0
        assert "fresh interpreters instead" in caplog.text
    finally:
        kids.close()


def test_spawn_method_never_forks(tmp_path: Path) -> None:
    starter = Starter(tmp_path / "zygote.log", method="spawn")
    proc = starter.spawn(argv("exit", "0"), "child", stderr_path=tmp_path / "child.log")
    try:
        assert proc.wait_ready(READY_S)["threads"] >= 1
        assert proc.wait(10.0) == 0
        assert starter.spawned == 1 and not starter.using_zygote
    finally:
        proc.stop()
        starter.close()


def test_other_commands_are_spawned_and_the_zygote_kept(children: Children) -> None:
    other = children.starter.spawn([sys.executable, "-c", "print('READY {}')"], "plain")
    children.procs.append(other)
    assert not isinstance(other.popen, ForkedChild)
    assert other.wait(10.0) == 0
    forked = children.start("exit", "0")
    assert isinstance(forked.popen, ForkedChild) and children.starter.using_zygote
    assert forked.wait(10.0) == 0
