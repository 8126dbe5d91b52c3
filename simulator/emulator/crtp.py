"""CRTP packet codecs for the Crazyflie emulator: framing, TOC entries, parameter values and
the commander / high-level commander / localization / supervisor packets cflib sends.

Layouts follow cflib 0.1.34 (the packer) and the Crazyflie firmware (the unpacker). Every
decoder raises ``CrtpError`` on a malformed packet; callers count and log it, never crash.
Decoded commands are ``Decoded(kind, values)`` with the values in the units of the cflib call
that produced them (so a test can compare them with what it passed to cflib).
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any

MAX_DATA = 30  # CRTP payload limit (CRTP_MAX_DATA_SIZE in the firmware)


class Port:
    CONSOLE = 0x0
    PARAM = 0x2
    COMMANDER = 0x3
    MEM = 0x4
    LOGGING = 0x5
    LOCALIZATION = 0x6
    COMMANDER_GENERIC = 0x7
    SETPOINT_HL = 0x8
    SUPERVISOR = 0x9
    PLATFORM = 0xD
    LINKCTRL = 0xF


class CrtpError(ValueError):
    """A packet that cannot be decoded (wrong size, unknown type, bad values)."""


@dataclass(frozen=True)
class Packet:
    """One CRTP packet: ``port`` (0-15), ``channel`` (0-3) and up to 30 payload bytes."""

    port: int
    channel: int
    data: bytes = b""

    @classmethod
    def from_datagram(cls, datagram: bytes) -> "Packet":
        """cflib's udp driver: one packet per datagram, header byte then payload."""
        if not datagram:
            raise CrtpError("empty datagram")
        if len(datagram) > MAX_DATA + 1:
            raise CrtpError(f"datagram of {len(datagram)} bytes; a CRTP packet has at most {MAX_DATA + 1}")
        header = datagram[0]
        return cls((header >> 4) & 0x0F, header & 0x03, bytes(datagram[1:]))

    @property
    def is_null(self) -> bool:
        """The null packet (header 0xFF with no payload), cflib's udp scan probe."""
        return self.port == Port.LINKCTRL and self.channel == 3 and not self.data

    def to_datagram(self) -> bytes:
        if len(self.data) > MAX_DATA:
            raise CrtpError(f"payload of {len(self.data)} bytes exceeds {MAX_DATA}")
        return bytes([((self.port & 0x0F) << 4) | (self.channel & 0x03)]) + self.data


@dataclass
class Decoded:
    """A decoded command: ``kind`` (e.g. ``full_state``) and its values (JSON-ready)."""

    kind: str
    values: dict[str, Any] = field(default_factory=dict)


def _unpack(fmt: str, data: bytes, what: str) -> tuple:
    size = struct.calcsize(fmt)
    if len(data) != size:
        raise CrtpError(f"{what}: expected {size} bytes, got {len(data)}")
    return struct.unpack(fmt, data)


def _finite(values: dict[str, Any], what: str) -> dict[str, Any]:
    for key, value in values.items():
        numbers = value if isinstance(value, list) else [value]
        if any(isinstance(v, float) and not math.isfinite(v) for v in numbers):
            raise CrtpError(f"{what}.{key}: not finite")
    return values


# --- parameters and log variables -----------------------------------------------------------

# Parameter type byte (low nibble of the TOC metadata) -> struct format; 0x40 marks read-only.
PARAM_TYPES = {"uint8": (0x08, "<B"), "uint16": (0x09, "<H"), "uint32": (0x0A, "<L"), "int8": (0x00, "<b"),
               "int16": (0x01, "<h"), "int32": (0x02, "<i"), "float": (0x06, "<f")}
PARAM_READ_ONLY = 0x40
# Log variable type ids (cflib LogTocElement.types) -> struct format.
LOG_TYPES = {0x01: "<B", 0x02: "<H", 0x03: "<L", 0x04: "<b", 0x05: "<h", 0x06: "<i", 0x07: "<f", 0x08: "<e"}
LOG_TYPE_IDS = {"uint8": 0x01, "uint16": 0x02, "uint32": 0x03, "int8": 0x04, "int16": 0x05, "int32": 0x06,
                "float": 0x07, "fp16": 0x08}


def pack_value(fmt: str, value: float) -> bytes:
    """Pack a number as a param/log value, saturating integers to the type's range."""
    if fmt in ("<f", "<e", "<d"):
        return struct.pack(fmt, float(value))
    bits = struct.calcsize(fmt) * 8
    signed = fmt[1].islower()
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
    number = round(value) if math.isfinite(value) else 0
    return struct.pack(fmt, min(hi, max(lo, number)))


def toc_name(group: str, name: str) -> bytes:
    return group.encode("ascii") + b"\0" + name.encode("ascii") + b"\0"


def toc_crc(entries: list[bytes]) -> int:
    """A TOC checksum (cflib caches TOCs by it); stable for a given TOC."""
    return zlib.crc32(b"".join(entries)) & 0xFFFFFFFF


# --- commander (port 3) and generic commander (port 7) ---------------------------------------

GENERIC_TYPES = {0: "stop_setpoint", 1: "velocity_world_legacy", 2: "zdistance_legacy", 5: "hover_legacy",
                 6: "full_state", 7: "position", 8: "velocity_world", 9: "zdistance", 10: "hover", 11: "manual"}


def decompress_quaternion(comp: int) -> list[float]:
    """The firmware's quatcompress.h: 32 bits -> [qx, qy, qz, qw] (largest component dropped)."""
    mask = (1 << 9) - 1
    i_largest = comp >> 30
    q = [0.0, 0.0, 0.0, 0.0]
    sum_squares = 0.0
    for i in range(3, -1, -1):
        if i != i_largest:
            mag = comp & mask
            negative = (comp >> 9) & 0x1
            comp >>= 10
            q[i] = (mag / mask) / math.sqrt(2.0) * (-1.0 if negative else 1.0)
            sum_squares += q[i] * q[i]
    q[i_largest] = math.sqrt(max(0.0, 1.0 - sum_squares))
    return q


def quaternion_yaw(q: list[float]) -> float:
    """Yaw (rad) of a [qx, qy, qz, qw] quaternion."""
    x, y, z, w = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def decode_rpyt(data: bytes) -> Decoded:
    """``Commander.send_setpoint(roll, pitch, yawrate, thrust)``: cflib sends -pitch."""
    roll, minus_pitch, yawrate, thrust = _unpack("<fffH", data, "rpyt")
    return Decoded("rpyt", _finite({"roll": roll, "pitch": -minus_pitch, "yawrate": yawrate, "thrust": thrust},
                                   "rpyt"))


def decode_generic(data: bytes) -> Decoded:
    """A generic-commander setpoint (channel 0): first byte is the setpoint type."""
    if not data:
        raise CrtpError("generic setpoint: empty")
    kind = GENERIC_TYPES.get(data[0])
    if kind is None:
        raise CrtpError(f"generic setpoint: unknown type {data[0]}")
    body = data[1:]
    if kind == "stop_setpoint":
        _unpack("<", body, kind)
        return Decoded(kind)
    if kind == "full_state":
        x, y, z, vx, vy, vz, ax, ay, az, quat, rr, pr, yr = _unpack("<hhhhhhhhhIhhh", body, kind)
        q = decompress_quaternion(quat)
        return Decoded(kind, {
            "pos": [x / 1000.0, y / 1000.0, z / 1000.0], "vel": [vx / 1000.0, vy / 1000.0, vz / 1000.0],
            "acc": [ax / 1000.0, ay / 1000.0, az / 1000.0], "orientation": q, "quat_packed": quat,
            "rollrate": rr / 1000.0, "pitchrate": pr / 1000.0, "yawrate": yr / 1000.0})
    if kind == "manual":
        roll, minus_pitch, yawrate, thrust16, rate = _unpack("<fffHB", body, kind)
        return Decoded(kind, _finite({"roll": roll, "pitch": -minus_pitch, "yawrate": yawrate,
                                      "thrust_percentage": (thrust16 - 10001) / (60000 - 10001) * 100.0,
                                      "rate": bool(rate)}, kind))
    a, b, c, d = _unpack("<ffff", body, kind)
    if kind == "position":
        values = {"x": a, "y": b, "z": c, "yaw": d}
    elif kind in ("velocity_world", "velocity_world_legacy"):
        values = {"vx": a, "vy": b, "vz": c, "yawrate": d if kind == "velocity_world" else -d}
    elif kind in ("hover", "hover_legacy"):
        values = {"vx": a, "vy": b, "yawrate": c if kind == "hover" else -c, "zdistance": d}
    else:  # zdistance, zdistance_legacy
        values = {"roll": a, "pitch": b, "yawrate": c if kind == "zdistance" else -c, "zdistance": d}
    return Decoded(kind, _finite(values, kind))


def decode_generic_meta(data: bytes) -> Decoded:
    """Generic-commander meta command (channel 1): only notify-setpoint-stop exists."""
    if not data or data[0] != 0:
        raise CrtpError(f"commander meta command: unknown type {data[0] if data else None}")
    (remain_ms,) = _unpack("<I", data[1:], "notify_setpoint_stop")
    return Decoded("notify_setpoint_stop", {"remain_valid_milliseconds": remain_ms})


# --- high-level commander (port 8) -----------------------------------------------------------

HL_SET_GROUP_MASK, HL_TAKEOFF, HL_LAND, HL_STOP, HL_GO_TO = 0, 1, 2, 3, 4
HL_START_TRAJECTORY, HL_DEFINE_TRAJECTORY, HL_TAKEOFF_2, HL_LAND_2 = 5, 6, 7, 8
HL_TAKEOFF_WITH_VELOCITY, HL_LAND_WITH_VELOCITY, HL_SPIRAL, HL_GO_TO_2, HL_START_TRAJECTORY_2 = 9, 10, 11, 12, 13
HL_UNSUPPORTED = {HL_TAKEOFF: "hl_takeoff_legacy", HL_LAND: "hl_land_legacy",
                  HL_START_TRAJECTORY: "hl_start_trajectory", HL_DEFINE_TRAJECTORY: "hl_define_trajectory",
                  HL_TAKEOFF_WITH_VELOCITY: "hl_takeoff_with_velocity", HL_LAND_WITH_VELOCITY: "hl_land_with_velocity",
                  HL_SPIRAL: "hl_spiral", HL_START_TRAJECTORY_2: "hl_start_trajectory"}


def decode_high_level(data: bytes) -> Decoded:
    """A high-level commander command; trajectories and spirals decode as unsupported."""
    if not data:
        raise CrtpError("high-level command: empty")
    cmd, body = data[0], data[1:]
    if cmd == HL_SET_GROUP_MASK:
        (mask,) = _unpack("<B", body, "hl_set_group_mask")
        return Decoded("hl_set_group_mask", {"group_mask": mask})
    if cmd == HL_STOP:
        (mask,) = _unpack("<B", body, "hl_stop")
        return Decoded("hl_stop", {"group_mask": mask})
    if cmd in (HL_TAKEOFF_2, HL_LAND_2):
        kind = "hl_takeoff" if cmd == HL_TAKEOFF_2 else "hl_land"
        mask, height, yaw, use_current_yaw, duration = _unpack("<Bff?f", body, kind)
        return Decoded(kind, _finite({"group_mask": mask, "height": height, "yaw": yaw,
                                      "use_current_yaw": bool(use_current_yaw), "duration": duration}, kind))
    if cmd == HL_GO_TO_2:
        mask, relative, linear, x, y, z, yaw, duration = _unpack("<BBBfffff", body, "hl_go_to")
    elif cmd == HL_GO_TO:
        mask, relative, x, y, z, yaw, duration = _unpack("<BBfffff", body, "hl_go_to")
        linear = 0
    elif cmd in HL_UNSUPPORTED:
        return Decoded(HL_UNSUPPORTED[cmd], {"raw": body.hex(), "unsupported": True})
    else:
        raise CrtpError(f"high-level command: unknown command {cmd}")
    return Decoded("hl_go_to", _finite({"group_mask": mask, "relative": bool(relative), "linear": bool(linear),
                                        "x": x, "y": y, "z": z, "yaw": yaw, "duration": duration}, "hl_go_to"))


# --- localization (port 6) and supervisor (port 9) -------------------------------------------

LOC_EMERGENCY_STOP, LOC_EMERGENCY_STOP_WATCHDOG, LOC_EXT_POSE = 3, 4, 8
LOC_GENERIC_NAMES = {0: "range_stream_report", 1: "range_stream_report_fp16", 2: "lpp_short_packet",
                     6: "gnss_nmea", 7: "gnss_proprietary", 9: "ext_pose_packed", 10: "lh_angle_stream",
                     11: "lh_persist_data", 12: "lh_matched_angle_stream"}


def decode_localization(channel: int, data: bytes) -> Decoded:
    """Localization port: extpos (channel 0) and the generic channel (emergency stops, extpose)."""
    if channel == 0:
        x, y, z = _unpack("<fff", data, "extpos")
        return Decoded("extpos", _finite({"x": x, "y": y, "z": z}, "extpos"))
    if channel != 1 or not data:
        raise CrtpError(f"localization: channel {channel} with {len(data)} bytes")
    kind, body = data[0], data[1:]
    if kind == LOC_EMERGENCY_STOP:  # trailing bytes tolerated: a stop must never be refused
        return Decoded("emergency_stop", {"via": "localization"})
    if kind == LOC_EMERGENCY_STOP_WATCHDOG:
        return Decoded("emergency_stop_watchdog", {"via": "localization"})
    if kind == LOC_EXT_POSE:
        x, y, z, qx, qy, qz, qw = _unpack("<fffffff", body, "extpose")
        return Decoded("extpose", _finite({"x": x, "y": y, "z": z, "quat": [qx, qy, qz, qw]}, "extpose"))
    if kind in LOC_GENERIC_NAMES:
        return Decoded(LOC_GENERIC_NAMES[kind], {"raw": body.hex(), "unsupported": True})
    raise CrtpError(f"localization: unknown generic type {kind}")


SUP_ARM, SUP_RECOVER, SUP_EMERGENCY_STOP, SUP_EMERGENCY_STOP_WATCHDOG = 0x01, 0x02, 0x03, 0x04
SUP_GET_STATE_BITFIELD = 0x0C
SUP_RESPONSE = 0x80


def decode_supervisor_command(data: bytes) -> Decoded:
    """Supervisor command channel (protocol >= 12): arm, recover, emergency stop (+ watchdog)."""
    if not data:
        raise CrtpError("supervisor command: empty")
    cmd, body = data[0], data[1:]
    if cmd == SUP_ARM:
        (do_arm,) = _unpack("<B", body, "arm")
        return Decoded("arm", {"do_arm": bool(do_arm), "via": "supervisor"})
    if cmd == SUP_RECOVER:
        return Decoded("crash_recovery", {"via": "supervisor"})
    if cmd == SUP_EMERGENCY_STOP:
        return Decoded("emergency_stop", {"via": "supervisor"})
    if cmd == SUP_EMERGENCY_STOP_WATCHDOG:
        return Decoded("emergency_stop_watchdog", {"via": "supervisor"})
    raise CrtpError(f"supervisor: unknown command {cmd}")
