"""Every node's frame handler against random and mutated frames (hypothesis, in a child process).

See tests/integration/handler_fuzz.py: the base station, vehicle, dummy, observer and SUMO
bridge handlers, each on a real NodeRuntime and zenoh session, take thousands of hostile frames
on every tag they subscribe to. Nothing may escape a handler, and the frames must be accounted
for as rejections (some are genuine replays that a handler may accept or ignore).
"""

from __future__ import annotations

import json

import pytest

from tests.integration.procs import EVENT_PREFIX, ProcSet, python_argv

pytestmark = pytest.mark.integration

EXAMPLES = 3000


@pytest.mark.timeout(240)
def test_no_frame_escapes_a_node_handler(procs: ProcSet) -> None:
    fuzz = procs.spawn(python_argv("tests.integration.handler_fuzz", "--examples", str(EXAMPLES)), "fuzz")
    code = fuzz.wait(220.0)
    lines = [line for line in fuzz.stdout_lines() if line.startswith(EVENT_PREFIX)]
    assert code == 0 and lines, fuzz.stderr_tail()
    result = json.loads(lines[-1][len(EVENT_PREFIX) :])
    assert result["escaped"] == [], "\n".join(result["escaped"])
    frames = result["frames"]
    assert sum(frames.values()) >= EXAMPLES * 0.9 and all(n > EXAMPLES // 20 for n in frames.values()), frames
    for handler, n in frames.items():
        rejected = sum(result["rejected"][handler].values())
        # Most frames are garbage; a genuine frame replayed on its own key may pass the checks.
        assert rejected >= n * 0.5, (handler, n, result["rejected"][handler])
