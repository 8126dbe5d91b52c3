"""Zenoh sessions and decoding subscriptions shared by every process.

Default: peer mode on loopback, multicast scouting off (nothing leaves the machine), one hub
endpoint that every process connects to; gossip makes the peers find each other. Pass a
Zenoh config file or ``connect`` endpoints to reach routers on other machines instead.
"""

from __future__ import annotations

import json
import logging
import threading
from collections import Counter
from dataclasses import dataclass
from typing import Callable

import zenoh

from swarm_common.wire import Message, WireError, decode

log = logging.getLogger("swarm.bus")
DEFAULT_PORT = 7450


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the bus: the loopback hub by default, or a Zenoh config / routers."""

    hub_port: int = DEFAULT_PORT
    is_hub: bool = False
    config_file: str | None = None
    connect: tuple[str, ...] = ()

    def zenoh_config(self) -> zenoh.Config:
        if self.config_file:
            return zenoh.Config.from_file(self.config_file)
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "true")
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
            conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
        elif self.is_hub:
            conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{self.hub_port}"]))
        else:
            conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
            conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{self.hub_port}"]))
        return conf

    def args(self) -> list[str]:
        """Command-line flags that give a child process the same bus."""
        out = ["--hub-port", str(self.hub_port)]
        if self.config_file:
            out += ["--zenoh-config", self.config_file]
        for endpoint in self.connect:
            out += ["--connect", endpoint]
        return out


def open_session(config: BusConfig) -> zenoh.Session:
    return zenoh.open(config.zenoh_config())


class BadMessages:
    """Counts (and logs, rate-limited) messages dropped for breaking the contract."""

    def __init__(self, owner: str) -> None:
        self.owner = owner
        self.counts: Counter[str] = Counter()
        self.lock = threading.Lock()

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def add(self, key: str, reason: str) -> None:
        with self.lock:
            self.counts[key] += 1
            n = self.counts[key]
        if n <= 3 or n % 100 == 0:
            log.warning("%s: dropped bad message #%d on %s: %s", self.owner, n, key, reason)


def subscribe(
    session: zenoh.Session,
    key: str,
    kind: type[Message],
    handler: Callable[[Message, str], None],
    bad: BadMessages,
    drones: set[str] | None = None,
):
    """Subscribe to ``key``; decoded, validated messages go to ``handler(msg, key)``."""

    def on_sample(sample: zenoh.Sample) -> None:
        key_str = str(sample.key_expr)
        try:
            msg = decode(sample.payload.to_bytes(), kind, drones)
        except WireError as exc:
            bad.add(key_str, str(exc))
            return
        try:
            handler(msg, key_str)
        except Exception as exc:  # a handler bug must not kill the process; it is counted
            bad.add(key_str, f"handler error: {type(exc).__name__}: {exc}")

    return session.declare_subscriber(key, on_sample)
