"""Wall-clock time and host names, as the bus sees them (docs/multi-machine.md "Clocks").

Every wall-clock read that ends up on the bus (a message's ``stamp``) or in a run record's
latency figures goes through ``wall_time``. Nothing that decides a control action or a fault
compares two processes' wall clocks: staleness is judged by ticks, simulation time and each
receiver's own monotonic clock. So hosts whose clocks disagree fly the same; only figures that
cross hosts need care, and the recorder estimates each host's offset from the traffic.

``SWARM_CLOCK_OFFSET`` (seconds, for tests): this process's wall clock runs that far ahead of
the machine's (negative: behind), as if its host's clock were off. Linux time namespaces shift
only the monotonic and boot clocks, so a test of disagreeing hosts needs this.
"""

from __future__ import annotations

import math
import os
import re
import socket
import time

CLOCK_OFFSET_ENV = "SWARM_CLOCK_OFFSET"
MAX_CLOCK_OFFSET = 86400.0  # s: beyond a day it is a typo, not a clock
MAX_HOST_NAME = 64  # characters of a host name carried on the wire

_offset: float | None = None


def clock_offset() -> float:
    """This process's wall-clock offset (s) from ``SWARM_CLOCK_OFFSET``; 0 when unset.

    Raises ValueError naming the variable when its value is not a finite number of seconds
    within a day."""
    global _offset
    if _offset is None:
        raw = os.environ.get(CLOCK_OFFSET_ENV, "").strip()
        try:
            value = float(raw) if raw else 0.0
        except ValueError:
            raise ValueError(f"{CLOCK_OFFSET_ENV}={raw!r} is not a number of seconds") from None
        if not (math.isfinite(value) and abs(value) <= MAX_CLOCK_OFFSET):
            raise ValueError(f"{CLOCK_OFFSET_ENV}={raw!r}: a clock offset is a finite number of seconds "
                             f"within +-{MAX_CLOCK_OFFSET:.0f}")
        _offset = value
    return _offset


def wall_time() -> float:
    """Seconds since the epoch on this host's wall clock (plus the test offset, if any)."""
    return time.time() + clock_offset()


# A host name on the wire: letters, digits, '.', '_' and '-', starting with a letter or digit.
HOST_NAME = re.compile(rf"[A-Za-z0-9][A-Za-z0-9._\-]{{0,{MAX_HOST_NAME - 1}}}")


def host_name() -> str:
    """This host's name as processes report it (telemetry): ``HOST_NAME``'s characters only (others
    become '-'), at most ``MAX_HOST_NAME`` of them. Hosts are told apart by it: give each its own."""
    name = re.sub(r"[^A-Za-z0-9._\-]", "-", socket.gethostname())[:MAX_HOST_NAME].lstrip("._-")
    return name if HOST_NAME.fullmatch(name) else "unknown"
