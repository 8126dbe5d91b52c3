"""The CRTP services of one emulated Crazyflie: link, platform, param and log TOCs, memory, commanders,
localization, supervisor, as cflib 0.1.34 and the radio bridge use them."""

from __future__ import annotations

import errno
import logging
import math
import socket
import struct
from dataclasses import dataclass
from typing import Any, Callable

from simulator.emulator import crtp
from simulator.emulator.crtp import CrtpError, Decoded, Packet, Port
from simulator.emulator.config import DroneSpec
from simulator.emulator.firmware import DroneModel

log = logging.getLogger("swarm.emulator")

LINK_SOURCE_REPLY = b"Bitcraze Crazyflie".ljust(crtp.MAX_DATA, b"\0")
LOG_MAX_BLOCKS, LOG_MAX_OPS, LOG_MAX_PAYLOAD = 16, 128, 26
BAD_RECORD_FIRST = 20  # bad packets recorded one by one, then every 100th


@dataclass
class ParamSpec:
    group: str
    name: str
    type: str
    default: float
    read_only: bool = False

    @property
    def full_name(self) -> str:
        return f"{self.group}.{self.name}"

    @property
    def fmt(self) -> str:
        return crtp.PARAM_TYPES[self.type][1]


PARAMS = (
    ParamSpec("stabilizer", "estimator", "uint8", 1),
    ParamSpec("stabilizer", "controller", "uint8", 1),
    ParamSpec("stabilizer", "stop", "uint8", 0),
    ParamSpec("commander", "enHighLevel", "uint8", 1),
    ParamSpec("kalman", "resetEstimation", "uint8", 0),
    ParamSpec("kalman", "initialX", "float", 0.0),
    ParamSpec("kalman", "initialY", "float", 0.0),
    ParamSpec("kalman", "initialZ", "float", 0.0),
    ParamSpec("locSrv", "extPosStdDev", "float", 0.01),
    ParamSpec("locSrv", "extQuatStdDev", "float", 4.5e-3),
    ParamSpec("firmware", "revision0", "uint32", 0x454D554C, read_only=True),
    ParamSpec("firmware", "modified", "uint8", 0, read_only=True),
)

LOG_VARIABLES: tuple[tuple[str, str, str, Callable[[DroneModel], float]], ...] = (
    ("stateEstimate", "x", "float", lambda m: m.pos[0]),
    ("stateEstimate", "y", "float", lambda m: m.pos[1]),
    ("stateEstimate", "z", "float", lambda m: m.pos[2]),
    ("stateEstimate", "vx", "float", lambda m: m.vel[0]),
    ("stateEstimate", "vy", "float", lambda m: m.vel[1]),
    ("stateEstimate", "vz", "float", lambda m: m.vel[2]),
    ("stateEstimate", "yaw", "float", lambda m: math.degrees(m.yaw)),
    ("locSrv", "x", "float", lambda m: m.extpos[0]),
    ("locSrv", "y", "float", lambda m: m.extpos[1]),
    ("locSrv", "z", "float", lambda m: m.extpos[2]),
    ("pm", "vbat", "float", lambda m: m.battery()),
    ("pm", "state", "int8", lambda m: 0),
    ("supervisor", "info", "uint16", lambda m: m.supervisor_bitfield()),
)

PARAM_READ_CH, PARAM_WRITE_CH, PARAM_MISC_CH = 1, 2, 3
MISC_SETBYNAME, MISC_VALUE_UPDATED, MISC_GET_EXTENDED_TYPE = 0, 1, 2
MISC_PERSISTENT = (3, 4, 5)
MISC_GET_DEFAULT_VALUE, MISC_GET_EXTENDED_TYPE_V2, MISC_GET_DEFAULT_VALUE_V2 = 6, 7, 8
TOC_ITEM_V2, TOC_INFO_V2 = 2, 3
LOG_CREATE, LOG_APPEND, LOG_DELETE, LOG_START, LOG_STOP, LOG_RESET, LOG_CREATE_V2, LOG_APPEND_V2 = range(8)


@dataclass
class LogBlock:
    variables: list[tuple[int, int]]  # (log variable index, fetch type id)
    period: float = 0.0  # s; 0: not started
    next_due: float = 0.0

    def size(self) -> int:
        return sum(struct.calcsize(crtp.LOG_TYPES[fetch]) for _, fetch in self.variables)


def _toc_entries(items: list[tuple[int, str, str]]) -> list[bytes]:
    return [bytes([meta]) + crtp.toc_name(group, name) for meta, group, name in items]


PARAM_TOC = _toc_entries([(crtp.PARAM_TYPES[p.type][0] | (crtp.PARAM_READ_ONLY if p.read_only else 0), p.group, p.name)
                          for p in PARAMS])
LOG_TOC = _toc_entries([(crtp.LOG_TYPE_IDS[kind], group, name) for group, name, kind, _ in LOG_VARIABLES])


class EmulatedCrazyflie:
    """The CRTP side of one drone: answers cflib, feeds decoded commands to its DroneModel."""

    def __init__(self, spec: DroneSpec, sock: socket.socket, model: DroneModel,
                 record: Callable[[dict[str, Any]], None]) -> None:
        self.spec = spec
        self.sock = sock
        self.model = model
        self.record = record
        self.client: tuple[str, int] | None = None
        self.params = {p.full_name: self._roundtrip(p, p.default) for p in PARAMS}
        self.log_blocks: dict[int, LogBlock] = {}
        self.bad_packets = 0
        self.packets = 0
        self.handlers: dict[int, Callable[[Packet, float], None]] = {
            Port.LINKCTRL: self._link, Port.PLATFORM: self._platform, Port.PARAM: self._param,
            Port.LOGGING: self._log, Port.MEM: self._mem, Port.COMMANDER: self._commander,
            Port.COMMANDER_GENERIC: self._generic, Port.SETPOINT_HL: self._high_level,
            Port.LOCALIZATION: self._localization, Port.SUPERVISOR: self._supervisor,
        }

    @staticmethod
    def _roundtrip(p: ParamSpec, value: float) -> float:
        return struct.unpack(p.fmt, crtp.pack_value(p.fmt, value))[0]

    # --- plumbing --------------------------------------------------------------------------
    def handle(self, datagram: bytes, addr: tuple[str, int], t: float) -> None:
        """One datagram from cflib; malformed or unexpected ones are counted, never fatal."""
        self.packets += 1
        try:
            packet = Packet.from_datagram(datagram)
        except CrtpError as exc:
            self.bad(str(exc), datagram)
            return
        # Replies go to the sender; only a sender of valid packets becomes the client that log
        # data streams to (a stray datagram or a scan probe must not steal the link).
        previous, self.client = self.client, addr
        if packet.is_null:
            self._send_raw(b"\xff")
            self.client = previous or addr
            return
        handler = self.handlers.get(packet.port)
        try:
            if handler is None:
                raise CrtpError(f"nothing listens on port {packet.port}")
            handler(packet, t)
        except (CrtpError, struct.error, IndexError, KeyError, ValueError) as exc:
            self.client = previous
            self.bad(f"port {packet.port} channel {packet.channel}: {exc}", datagram)
        except Exception as exc:  # an emulator bug must not take the drone down; it is counted
            self.client = previous
            log.exception("%s: handler error", self.spec.id)
            self.bad(f"handler error {type(exc).__name__}: {exc}", datagram)

    def bad(self, reason: str, datagram: bytes) -> None:
        self.bad_packets += 1
        n = self.bad_packets
        if n <= 3 or n % 100 == 0:
            log.warning("%s: bad packet #%d: %s", self.spec.id, n, reason)
        if n <= BAD_RECORD_FIRST or n % 100 == 0:
            self.record({"event": "bad-packet", "drone": self.spec.id, "reason": reason, "count": n,
                         "raw": datagram[:40].hex()})

    def send(self, port: int, channel: int, data: bytes) -> None:
        self._send_raw(Packet(port, channel, bytes(data)).to_datagram())

    def _send_raw(self, datagram: bytes) -> None:
        if self.client is None:
            return
        try:
            self.sock.sendto(datagram, self.client)
        except OSError as exc:
            log.debug("%s: send to %s failed: %s", self.spec.id, self.client, exc)

    def _command(self, cmd: Decoded, t: float) -> None:
        """Apply a command to the model; its record entry is written before the phases it caused."""
        entry: dict[str, Any] = {"event": "packet", "drone": self.spec.id, "kind": cmd.kind, "values": cmd.values}
        if cmd.kind == "extpos":
            entry["true_pos"] = [round(float(p), 5) for p in self.model.pos]
        emit, caused = self.model.emit, []
        self.model.emit = lambda what, **details: caused.append((what, details))
        try:
            ignored = self.model.command(cmd, t)
        finally:
            self.model.emit = emit
        if ignored:
            entry["ignored"] = ignored
        self.record(entry)
        for what, details in caused:
            emit(what, **details)

    # --- link control, platform, memory ---------------------------------------------------------
    def _link(self, packet: Packet, t: float) -> None:
        if packet.channel == 0:  # echo: cflib's latency pings
            self.send(Port.LINKCTRL, 0, packet.data)
        elif packet.channel == 1:  # source: cflib's protocol-versioning probe
            self.send(Port.LINKCTRL, 1, LINK_SOURCE_REPLY)
        elif packet.channel != 2:  # 2 is the sink: dropped
            raise CrtpError(f"link control channel {packet.channel}")

    def _platform(self, packet: Packet, t: float) -> None:
        data = packet.data
        if packet.channel == 1:  # version commands
            if data[0] == 0:
                self.send(Port.PLATFORM, 1, bytes([0, self.spec.protocol_version]))
            elif data[0] == 1:
                self.send(Port.PLATFORM, 1, b"\x01" + b"2026.01-emulator")
            elif data[0] == 2:
                self.send(Port.PLATFORM, 1, b"\x02" + b"Crazyflie emulator")
            else:
                raise CrtpError(f"platform version command {data[0]}")
        elif packet.channel == 0:
            if data[0] == 0:
                self._command(Decoded("continuous_wave", {"enabled": bool(data[1])}), t)
            elif data[0] == 1:
                self._command(Decoded("arm", {"do_arm": bool(data[1]), "via": "platform"}), t)
            elif data[0] == 2:
                self._command(Decoded("crash_recovery", {"via": "platform"}), t)
            elif data[0] == 3:
                self._command(Decoded("user_notification", {"success": bool(data[1])}), t)
            else:
                raise CrtpError(f"platform command {data[0]}")
        elif packet.channel == 2:
            self._command(Decoded("app_channel", {"raw": data.hex()}), t)
        else:
            raise CrtpError(f"platform channel {packet.channel}")

    def _mem(self, packet: Packet, t: float) -> None:
        data = packet.data
        if packet.channel == 0:
            if data[0] == 0:  # protocol version of the memory subsystem
                self.send(Port.MEM, 0, bytes([0, 1]))
            elif data[0] == 1:  # number of memories: none emulated
                self.send(Port.MEM, 0, bytes([1, 0]))
            elif data[0] == 2:  # details of memory n: no such memory
                self.send(Port.MEM, 0, bytes([2, data[1]]))
            else:
                raise CrtpError(f"memory info command {data[0]}")
        elif packet.channel in (1, 2):  # read / write: id, address, ...: no such memory
            if len(data) < 5:
                raise CrtpError("memory read/write: short packet")
            self.send(Port.MEM, packet.channel, data[:5] + bytes([errno.ENOENT]))
        else:
            raise CrtpError(f"memory channel {packet.channel}")

    # --- parameters ------------------------------------------------------------------------------
    def _param(self, packet: Packet, t: float) -> None:
        data, ch = packet.data, packet.channel
        if ch == 0:
            self._toc(Port.PARAM, PARAM_TOC, data, b"")
        elif ch == PARAM_READ_CH:
            (ident,) = struct.unpack("<H", data)
            if ident >= len(PARAMS):
                self.send(Port.PARAM, ch, data[:2] + bytes([errno.ENOENT]))
                return
            p = PARAMS[ident]
            self.send(Port.PARAM, ch, data[:2] + b"\0" + crtp.pack_value(p.fmt, self.params[p.full_name]))
        elif ch == PARAM_WRITE_CH:
            (ident,) = struct.unpack("<H", data[:2])
            if ident >= len(PARAMS) or PARAMS[ident].read_only:
                raise CrtpError(f"param write to {'read-only' if ident < len(PARAMS) else 'unknown'} id {ident}")
            p = PARAMS[ident]
            (value,) = struct.unpack(p.fmt, data[2:])
            self.send(Port.PARAM, ch, data[:2] + crtp.pack_value(p.fmt, value))  # the firmware's ack: an echo
            self._set_param(p, value, "write", t)
        elif ch == PARAM_MISC_CH:
            self._param_misc(data, t)

    def _param_misc(self, data: bytes, t: float) -> None:
        cmd = data[0]
        if cmd == MISC_SETBYNAME:
            group, name, rest = data[1:].split(b"\0", 2)
            full = f"{group.decode('ascii')}.{name.decode('ascii')}"
            names = [p.full_name for p in PARAMS]
            reply = data[:len(group) + len(name) + 3]
            if full not in names:
                self.send(Port.PARAM, PARAM_MISC_CH, reply + bytes([errno.ENOENT]))
                return
            ident = names.index(full)
            p = PARAMS[ident]
            if p.read_only or not rest or rest[0] & 0x0F != crtp.PARAM_TYPES[p.type][0]:
                self.send(Port.PARAM, PARAM_MISC_CH, reply + bytes([errno.EACCES if p.read_only else errno.EINVAL]))
                return
            (value,) = struct.unpack(p.fmt, rest[1:])
            self.send(Port.PARAM, PARAM_MISC_CH, reply + b"\0")
            self._set_param(p, value, "set-by-name", t)
            self.send(Port.PARAM, PARAM_MISC_CH, bytes([MISC_VALUE_UPDATED]) + struct.pack("<H", ident)
                      + crtp.pack_value(p.fmt, self.params[p.full_name]))
            return
        (ident,) = struct.unpack("<H", data[1:3])
        known = ident < len(PARAMS)
        if cmd in (MISC_GET_EXTENDED_TYPE, MISC_GET_EXTENDED_TYPE_V2):
            status = b"" if cmd == MISC_GET_EXTENDED_TYPE else (b"\0" if known else bytes([errno.ENOENT]))
            self.send(Port.PARAM, PARAM_MISC_CH, data[:3] + status + (b"\0" if known else b""))
        elif cmd in (MISC_GET_DEFAULT_VALUE, MISC_GET_DEFAULT_VALUE_V2):
            if not known:
                self.send(Port.PARAM, PARAM_MISC_CH, data[:3] + bytes([errno.ENOENT]))
                return
            p = PARAMS[ident]
            status = b"\0" if cmd == MISC_GET_DEFAULT_VALUE_V2 else b""
            self.send(Port.PARAM, PARAM_MISC_CH, data[:3] + status + crtp.pack_value(p.fmt, p.default))
        elif cmd in MISC_PERSISTENT:  # nothing is persistent here
            self.send(Port.PARAM, PARAM_MISC_CH, data[:3] + bytes([errno.ENOENT]))
        else:
            raise CrtpError(f"param misc command {cmd}")

    def _set_param(self, p: ParamSpec, value: float, via: str, t: float) -> None:
        value = self._roundtrip(p, value)
        self.params[p.full_name] = value
        self.record({"event": "param", "drone": self.spec.id, "name": p.full_name, "value": value, "via": via})
        m = self.model
        if p.full_name == "commander.enHighLevel":
            m.hl_enabled = bool(value)
        elif p.full_name == "stabilizer.stop":
            m.stabilizer_stop = bool(value)
        elif p.full_name == "kalman.resetEstimation" and value:
            m.emit("estimator-reset")
            self.params[p.full_name] = 0  # the firmware clears the flag once the estimator is reset
        m.update(t)

    # --- logging ------------------------------------------------------------------------------------
    def _toc(self, port: int, entries: list[bytes], data: bytes, info_extra: bytes) -> None:
        cmd = data[0]
        if cmd == TOC_INFO_V2:
            self.send(port, 0, bytes([TOC_INFO_V2]) + struct.pack("<HI", len(entries), crtp.toc_crc(entries))
                      + info_extra)
        elif cmd == TOC_ITEM_V2:
            (ident,) = struct.unpack("<H", data[1:3])
            if ident >= len(entries):
                raise CrtpError(f"TOC item {ident} of {len(entries)}")
            self.send(port, 0, data[:3] + entries[ident])
        else:
            raise CrtpError(f"TOC command {cmd} (only the v2 TOC, protocol >= 4, is emulated)")

    def _log(self, packet: Packet, t: float) -> None:
        data = packet.data
        if packet.channel == 0:
            self._toc(Port.LOGGING, LOG_TOC, data, bytes([LOG_MAX_BLOCKS, LOG_MAX_OPS]))
            return
        if packet.channel != 1:
            raise CrtpError(f"log channel {packet.channel}")
        cmd = data[0]
        if cmd == LOG_RESET:
            self.log_blocks.clear()
            self.send(Port.LOGGING, 1, bytes([LOG_RESET, 0, 0]))
            return
        block_id = data[1]
        if cmd in (LOG_CREATE_V2, LOG_APPEND_V2):
            status = self._log_block_variables(cmd, block_id, data[2:])
        elif cmd == LOG_START:
            block = self.log_blocks.get(block_id)
            if block is not None:
                block.period = max(1, data[2]) * 0.01
                block.next_due = t
            status = 0 if block is not None else errno.ENOENT
        elif cmd == LOG_STOP:
            block = self.log_blocks.get(block_id)
            if block is not None:
                block.period = 0.0
            status = 0 if block is not None else errno.ENOENT
        elif cmd == LOG_DELETE:
            status = 0 if self.log_blocks.pop(block_id, None) is not None else errno.ENOENT
        else:
            raise CrtpError(f"log command {cmd} (only the v2 commands, protocol >= 4, are emulated)")
        self.send(Port.LOGGING, 1, bytes([cmd, block_id, status]))

    def _log_block_variables(self, cmd: int, block_id: int, ops: bytes) -> int:
        if len(ops) % 3:
            raise CrtpError("log block: variables come as (type, id16) triples")
        exists = block_id in self.log_blocks
        if cmd == LOG_CREATE_V2 and exists:
            return errno.EEXIST
        if cmd == LOG_APPEND_V2 and not exists:
            return errno.ENOENT
        if cmd == LOG_CREATE_V2 and len(self.log_blocks) >= LOG_MAX_BLOCKS:
            return errno.ENOMEM
        variables = []
        for i in range(0, len(ops), 3):
            fetch, ident = ops[i] & 0x0F, struct.unpack("<H", ops[i + 1:i + 3])[0]
            if ident >= len(LOG_VARIABLES) or fetch not in crtp.LOG_TYPES:
                return errno.ENOENT
            variables.append((ident, fetch))
        block = self.log_blocks.get(block_id, LogBlock([]))
        candidate = LogBlock(block.variables + variables, block.period, block.next_due)
        if candidate.size() > LOG_MAX_PAYLOAD:
            return errno.E2BIG
        self.log_blocks[block_id] = candidate
        return 0

    def emit_log_data(self, t: float) -> None:
        """Send the data of every started log block that is due."""
        stamp = int(t * 1000) & 0xFFFFFF
        for block_id, block in self.log_blocks.items():
            if block.period <= 0 or t < block.next_due:
                continue
            block.next_due = max(block.next_due + block.period, t - block.period)
            payload = b"".join(crtp.pack_value(crtp.LOG_TYPES[fetch], float(LOG_VARIABLES[ident][3](self.model)))
                               for ident, fetch in block.variables)
            self.send(Port.LOGGING, 2, bytes([block_id]) + stamp.to_bytes(3, "little") + payload)

    # --- flight commands ------------------------------------------------------------------------------
    def _commander(self, packet: Packet, t: float) -> None:
        if packet.channel != 0:
            raise CrtpError(f"commander channel {packet.channel}")
        self._command(crtp.decode_rpyt(packet.data), t)

    def _generic(self, packet: Packet, t: float) -> None:
        if packet.channel == 0:
            self._command(crtp.decode_generic(packet.data), t)
        elif packet.channel == 1:
            self._command(crtp.decode_generic_meta(packet.data), t)
        else:
            raise CrtpError(f"generic commander channel {packet.channel}")

    def _high_level(self, packet: Packet, t: float) -> None:
        self._command(crtp.decode_high_level(packet.data), t)

    def _localization(self, packet: Packet, t: float) -> None:
        self._command(crtp.decode_localization(packet.channel, packet.data), t)

    def _supervisor(self, packet: Packet, t: float) -> None:
        if self.spec.protocol_version < 12:
            raise CrtpError(f"no supervisor port before protocol 12 (this drone speaks {self.spec.protocol_version})")
        data = packet.data
        if packet.channel == 0:
            if data[0] != crtp.SUP_GET_STATE_BITFIELD:
                raise CrtpError(f"supervisor info command {data[0]}")
            self.send(Port.SUPERVISOR, 0, bytes([crtp.SUP_RESPONSE | data[0]])
                      + struct.pack("<H", self.model.supervisor_bitfield()))
            return
        if packet.channel != 1:
            raise CrtpError(f"supervisor channel {packet.channel}")
        cmd = crtp.decode_supervisor_command(data)
        self._command(cmd, t)
        m = self.model
        if cmd.kind == "arm":
            self.send(Port.SUPERVISOR, 1, bytes([crtp.SUP_RESPONSE | data[0], not m.locked, m.armed]))
        elif cmd.kind == "crash_recovery":
            self.send(Port.SUPERVISOR, 1, bytes([crtp.SUP_RESPONSE | data[0], not m.crashed, not m.crashed]))
