"""The emulator's flight record: JSON lines of packets, phase changes and 10 Hz states (docs/emulator.md)."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

from swarm_common.runrecord import json_default


class FlightRecord:
    """JSON lines, one per entry, flushed as written (survives SIGTERM and SIGKILL)."""

    def __init__(self, path: Path | None) -> None:
        self.lock = threading.Lock()
        self.file = None
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self.file = open(path, "a", encoding="utf-8")

    def write(self, entry: dict[str, Any]) -> None:
        if self.file is None:
            return
        line = json.dumps(entry, separators=(",", ":"), allow_nan=False, default=json_default) + "\n"
        with self.lock:
            if self.file is not None:
                self.file.write(line)
                self.file.flush()

    def close(self) -> None:
        with self.lock:
            if self.file is not None:
                self.file.close()
                self.file = None


def load_record(path: str | Path) -> list[dict[str, Any]]:
    """Entries of an emulator record, in order; a torn last line (process killed mid-write) is skipped.

    Every entry has ``t`` (s since emulator start), ``event`` and, except ``start``/``stop``/``behind``,
    ``drone``. Events: ``packet`` (``kind``, ``values``, optional ``ignored``), ``phase``
    (``what``), ``state`` (``pos``, ``vel``, ``yaw``, ``motors``, ``mode``, ``hl``, ``crashed``,
    ``locked``), ``param`` (``name``, ``value``), ``bad-packet`` (``reason``, ``count``), ``behind``
    (``lost``: s of flight every drone lost to a stall of the emulator).
    """
    entries = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        try:
            entries.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return entries
