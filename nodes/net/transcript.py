"""A party's transcript for audits: one JSON object per accepted frame, appended to a file.

``{"round": int, "kind": "announce"|"share"|"aggregate"|"result"|"abort"|"groupkey", "sender":
str, "values": [...] (shares and aggregates: ring elements as unsigned ints; a group key: its
32 bytes), "index": [...] (results), "offset": float (a vertex result's)}``
per line. A share's values are what the party decrypted: the transcript holds exactly what that
party learnt, so an audit can replay an attack over it (tests/integration/test_transcripts.py).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import IO

from mpccsas.errors import ConfigError
from mpccsas.events import Accepted


def add_argument(parser: argparse.ArgumentParser, what: str) -> None:
    """``--transcript FILE`` for a node that records ``what`` it accepts."""
    parser.add_argument(
        "--transcript", type=Path, default=None, metavar="FILE",
        help=f"append {what} to FILE, a JSON object a line (see nodes/net/transcript.py)",
    )  # fmt: skip


class Transcript:
    """Appends records to ``path`` (created with its folder; a line per record, flushed)."""

    def __init__(self, path: Path) -> None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._file: IO[str] = path.open("a", encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"--transcript: cannot write {path}: {exc}") from exc

    def write(self, record: Accepted) -> None:
        self._file.write(json.dumps(record.to_json(), separators=(",", ":")) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()
