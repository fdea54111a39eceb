"""The iRobot Create 2 Open Interface (OI): opcodes, sensor packets, stream frames.

Written from iRobot's "Create 2 Open Interface (OI) Specification based on the iRobot Roomba
600" (the 2015/2018 editions). Everything here is bytes in, values out; no I/O. The driver
(`mintime.robots.create2.Create2`) and the simulated robot (`mintime.robots.create2_sim`)
both speak through it, so they cannot disagree with each other unless they disagree with it.

Conventions of the OI that matter here:

- The serial link runs at 115200 baud, 8N1, no flow control.
- Commands are an opcode byte followed by a fixed number of data bytes (Stream, Query List and
  Song carry a count). Multi-byte values are big-endian (high byte first), two's complement
  when signed.
- Drive Direct (145) takes the *right* wheel's velocity first, then the left's, each in
  -500..500 mm/s. `drive_direct(left, right)` takes them in the natural order and writes them
  in the OI's.
- Sensor packets (ids 7..58) have 1 or 2 data bytes (`PACKETS`); group ids (0..6, 100, 101,
  106, 107) stand for runs of them (`GROUPS`).
- Stream (148) makes the robot send, every 15 ms, the frame
  ``[19][n][id 1][data 1...][id 2][data 2...]...[checksum]``, where ``n`` counts the bytes
  between itself and the checksum and the checksum makes the low 8 bits of the sum of *all*
  the frame's bytes (header and checksum included) zero.
- Query List (149) and Sensors (142) answer once with the packets' data bytes only: no header,
  no ids, no checksum.

`StreamParser` turns a byte stream holding stream frames (possibly split anywhere, with
garbage, corrupted or lost frames in between) into decoded frames: it knows the frame's exact
length and id layout from the packet list it asked for, so it accepts a frame only when the
header, the length byte, every id at its place and the checksum all agree, and otherwise
discards one byte and searches again (a false header inside garbage is skipped without losing
the real frame behind it).

Tested in tests/test_create2.py against byte sequences worked out by hand from the spec.

One concept, one module (a little over 500 lines): one specification's encoding, the opcodes,
packet tables and the frame parser that must agree with each other byte for byte.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

#: The OI's baud rate (the Create 2's default; the spec's "Baud" command can change it).
BAUD_RATE = 115200
#: The robot sends a stream frame every 15 ms (spec, "Stream" command).
STREAM_PERIOD = 0.015
#: The stream frame's header byte.
STREAM_HEADER = 19
#: Drive Direct's wheel velocity range, mm/s (spec, "Drive Direct").
MAX_WHEEL_VELOCITY = 500
#: Drive's radius range and its special values (spec, "Drive").
MAX_RADIUS = 2000
RADIUS_STRAIGHT = 32767
RADIUS_TURN_CLOCKWISE = -1
RADIUS_TURN_COUNTER_CLOCKWISE = 1
#: The distance between the wheels, mm (spec, "Drive": 235 mm).
WHEEL_BASE_MM = 235.0
#: Wheel diameter (mm) and encoder counts per wheel revolution (spec, packets 43/44).
WHEEL_DIAMETER_MM = 72.0
COUNTS_PER_REVOLUTION = 508.8
#: Millimetres of wheel travel per encoder count: pi * 72 / 508.8 = 0.4446 mm.
MM_PER_COUNT = math.pi * WHEEL_DIAMETER_MM / COUNTS_PER_REVOLUTION


class Opcode(enum.IntEnum):
    """The OI commands used here (spec, "Open Interface Commands")."""

    RESET = 7
    START = 128
    BAUD = 129
    SAFE = 131
    FULL = 132
    POWER = 133
    SPOT = 134
    CLEAN = 135
    MAX = 136
    DRIVE = 137
    MOTORS = 138
    LEDS = 139
    SONG = 140
    PLAY = 141
    SENSORS = 142
    SEEK_DOCK = 143
    PWM_MOTORS = 144
    DRIVE_DIRECT = 145
    DRIVE_PWM = 146
    STREAM = 148
    QUERY_LIST = 149
    PAUSE_RESUME_STREAM = 150
    SCHEDULING_LEDS = 162
    DIGIT_LEDS_RAW = 163
    DIGIT_LEDS_ASCII = 164
    BUTTONS = 165
    SCHEDULE = 167
    SET_DAY_TIME = 168
    STOP = 173


#: Data bytes after each fixed-length opcode (Stream, Query List and Song are variable).
COMMAND_DATA_BYTES: dict[int, int] = {
    Opcode.RESET: 0, Opcode.START: 0, Opcode.BAUD: 1, Opcode.SAFE: 0, Opcode.FULL: 0,
    Opcode.POWER: 0, Opcode.SPOT: 0, Opcode.CLEAN: 0, Opcode.MAX: 0, Opcode.DRIVE: 4,
    Opcode.MOTORS: 1, Opcode.LEDS: 3, Opcode.PLAY: 1, Opcode.SENSORS: 1,
    Opcode.SEEK_DOCK: 0, Opcode.PWM_MOTORS: 3, Opcode.DRIVE_DIRECT: 4, Opcode.DRIVE_PWM: 4,
    Opcode.PAUSE_RESUME_STREAM: 1, Opcode.SCHEDULING_LEDS: 2, Opcode.DIGIT_LEDS_RAW: 4,
    Opcode.DIGIT_LEDS_ASCII: 4, Opcode.BUTTONS: 1, Opcode.SCHEDULE: 15,
    Opcode.SET_DAY_TIME: 3, Opcode.STOP: 0,
}
VARIABLE_LENGTH_COMMANDS = (Opcode.STREAM, Opcode.QUERY_LIST, Opcode.SONG)


class OIMode(enum.IntEnum):
    """Packet 35, the OI mode."""

    OFF = 0
    PASSIVE = 1
    SAFE = 2
    FULL = 3


class ChargingState(enum.IntEnum):
    """Packet 21, the charging state."""

    NOT_CHARGING = 0
    RECONDITIONING = 1
    FULL_CHARGING = 2
    TRICKLE_CHARGING = 3
    WAITING = 4
    FAULT = 5


#: Charging states in which the battery is taking charge (trickle: it is full).
CHARGING_STATES = (ChargingState.RECONDITIONING, ChargingState.FULL_CHARGING,
                   ChargingState.TRICKLE_CHARGING)

# Packet 7's bits, packet 34's bits.
BUMP_RIGHT = 0x01
BUMP_LEFT = 0x02
WHEEL_DROP_RIGHT = 0x04
WHEEL_DROP_LEFT = 0x08
SOURCE_INTERNAL_CHARGER = 0x01
SOURCE_HOME_BASE = 0x02


@dataclass(frozen=True)
class Packet:
    """A sensor packet: its id, name, number of data bytes and signedness."""

    id: int
    name: str
    size: int
    signed: bool = False

    def decode(self, data: bytes | bytearray | memoryview) -> int:
        if len(data) != self.size:
            raise ValueError(f"packet {self.id} ({self.name}) has {self.size} data bytes, "
                             f"got {len(data)}")
        return int.from_bytes(bytes(data), "big", signed=self.signed)

    def encode(self, value: int) -> bytes:
        """The data bytes of `value`; out-of-range values wrap as the robot's counters do."""
        value = int(value)
        bits = 8 * self.size
        value &= (1 << bits) - 1
        return value.to_bytes(self.size, "big")


_PACKET_TABLE: tuple[tuple[int, str, int, bool], ...] = (
    (7, "bumps_wheel_drops", 1, False),
    (8, "wall", 1, False),
    (9, "cliff_left", 1, False),
    (10, "cliff_front_left", 1, False),
    (11, "cliff_front_right", 1, False),
    (12, "cliff_right", 1, False),
    (13, "virtual_wall", 1, False),
    (14, "wheel_overcurrents", 1, False),
    (15, "dirt_detect", 1, False),
    (16, "unused_16", 1, False),
    (17, "ir_omni", 1, False),
    (18, "buttons", 1, False),
    (19, "distance", 2, True),          # mm since the last report (mean of both wheels)
    (20, "angle", 2, True),             # degrees since the last report, counter-clockwise +
    (21, "charging_state", 1, False),
    (22, "voltage", 2, False),          # mV
    (23, "current", 2, True),           # mA, negative when discharging
    (24, "temperature", 1, True),       # degrees C
    (25, "battery_charge", 2, False),   # mAh
    (26, "battery_capacity", 2, False),  # mAh
    (27, "wall_signal", 2, False),
    (28, "cliff_left_signal", 2, False),
    (29, "cliff_front_left_signal", 2, False),
    (30, "cliff_front_right_signal", 2, False),
    (31, "cliff_right_signal", 2, False),
    (32, "unused_32", 1, False),
    (33, "unused_33", 2, False),
    (34, "charging_sources", 1, False),
    (35, "oi_mode", 1, False),
    (36, "song_number", 1, False),
    (37, "song_playing", 1, False),
    (38, "stream_packets", 1, False),
    (39, "requested_velocity", 2, True),
    (40, "requested_radius", 2, True),
    (41, "requested_right_velocity", 2, True),
    (42, "requested_left_velocity", 2, True),
    # The spec calls the encoder counts signed and says they roll over at +-32768; the
    # driver differences them modulo 2**16, which is right either way.
    (43, "left_encoder_counts", 2, True),
    (44, "right_encoder_counts", 2, True),
    (45, "light_bumper", 1, False),
    (46, "light_bump_left_signal", 2, False),
    (47, "light_bump_front_left_signal", 2, False),
    (48, "light_bump_center_left_signal", 2, False),
    (49, "light_bump_center_right_signal", 2, False),
    (50, "light_bump_front_right_signal", 2, False),
    (51, "light_bump_right_signal", 2, False),
    (52, "ir_left", 1, False),
    (53, "ir_right", 1, False),
    (54, "left_motor_current", 2, True),
    (55, "right_motor_current", 2, True),
    (56, "main_brush_motor_current", 2, True),
    (57, "side_brush_motor_current", 2, True),
    (58, "stasis", 1, False),
)
#: Sensor packets by id.
PACKETS: dict[int, Packet] = {row[0]: Packet(*row) for row in _PACKET_TABLE}
#: Sensor packet ids by name.
PACKET_IDS: dict[str, int] = {p.name: p.id for p in PACKETS.values()}
#: Group packet ids: the single packets each stands for, in order (spec, "Sensor Packets").
GROUPS: dict[int, tuple[int, ...]] = {
    0: tuple(range(7, 27)), 1: tuple(range(7, 17)), 2: tuple(range(17, 21)),
    3: tuple(range(21, 27)), 4: tuple(range(27, 35)), 5: tuple(range(35, 43)),
    6: tuple(range(7, 43)), 100: tuple(range(7, 59)), 101: tuple(range(43, 59)),
    106: tuple(range(46, 52)), 107: tuple(range(54, 59)),
}


def expand(ids: Iterable[int]) -> tuple[int, ...]:
    """Packet ids with each group id replaced by its single packets (ValueError if unknown)."""
    out: list[int] = []
    for packet_id in ids:
        packet_id = int(packet_id)
        if packet_id in GROUPS:
            out.extend(GROUPS[packet_id])
        elif packet_id in PACKETS:
            out.append(packet_id)
        else:
            raise ValueError(f"unknown Create 2 sensor packet id {packet_id}")
    return tuple(out)


def data_size(ids: Iterable[int]) -> int:
    """Bytes of data a Sensors / Query List reply to `ids` holds."""
    return sum(PACKETS[i].size for i in expand(ids))


# -- commands ------------------------------------------------------------------------------------
def _byte(name: str, value: int) -> int:
    value = int(value)
    if not 0 <= value <= 255:
        raise ValueError(f"{name} must be a byte (0..255), got {value}")
    return value


def _int16(value: int) -> bytes:
    return (int(value) & 0xFFFF).to_bytes(2, "big")


def start() -> bytes:
    """Start (128): open the OI; the robot enters Passive mode."""
    return bytes([Opcode.START])


def safe() -> bytes:
    """Safe (131): full control, but the robot stops and reverts to Passive on a cliff, a
    wheel drop or a powered charger."""
    return bytes([Opcode.SAFE])


def full() -> bytes:
    """Full (132): full control with the cliff, wheel-drop and charger safety off."""
    return bytes([Opcode.FULL])


def stop() -> bytes:
    """Stop (173): close the OI; streams stop and the robot no longer answers commands."""
    return bytes([Opcode.STOP])


def power_down() -> bytes:
    """Power (133): power the robot down (Passive mode)."""
    return bytes([Opcode.POWER])


def seek_dock() -> bytes:
    """Seek Dock (143): drive to the Home Base and charge (the robot enters Passive mode)."""
    return bytes([Opcode.SEEK_DOCK])


def check_velocity(name: str, value: float) -> int:
    """A wheel velocity rounded to an int mm/s in -500..500, or ValueError."""
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    velocity = round(float(value))
    if abs(velocity) > MAX_WHEEL_VELOCITY:
        raise ValueError(f"{name} must be in -{MAX_WHEEL_VELOCITY}..{MAX_WHEEL_VELOCITY} mm/s, "
                         f"got {value}")
    return velocity


def drive_direct(left: float, right: float) -> bytes:
    """Drive Direct (145): wheel velocities in mm/s (-500..500), written right wheel first."""
    left_v = check_velocity("left wheel velocity", left)
    right_v = check_velocity("right wheel velocity", right)
    return bytes([Opcode.DRIVE_DIRECT]) + _int16(right_v) + _int16(left_v)


#: Zero bytes the watchdog's stop starts with (`stop_after_any`): more than any command the
#: driver sends can still owe after it was cut off (its Stream of 18 packets: 18 ids).
STOP_PADDING = 32


def stop_after_any() -> bytes:
    """Drive Direct 0 0 that stops the robot even after a command left half written.

    The OI reads a command as an opcode and then its data bytes, with no timeout between
    them. A writer killed in the middle of a command (pyserial writes a 5-byte Drive Direct in
    pieces when the line's output buffer is nearly full) leaves the OI waiting for the rest,
    and a plain Drive Direct 0 0 written next would be read as that rest: [145, hi, lo] +
    [145, 0, 0, 0, 0] is Drive Direct (hi lo, 0x9100) followed by three ignored zeros, and the
    robot does not stop. So the stop is `STOP_PADDING` zero bytes and then Drive Direct 0 0:
    the zeros complete whatever command was cut off (every command whose remaining data is at
    most 32 bytes: each fixed-length one, Schedule's 15 being the longest; Song, whose count
    or notes the zeros fill; Stream and Query List cut off after their count byte owe that
    many ids, the driver's Stream 18), zeros left over at a command boundary are no opcode and
    the OI skips them, and the Drive Direct 0 0 is read from its own opcode: it is the last
    command the robot executes. A command cut off in the middle completes with zeros and runs
    for the 3 ms the remaining bytes take on the line at 115200 baud. The 37 bytes go out in
    one ``write()``, which the kernel's tty layer does not interleave with another process's
    writes to the same port (it holds the tty's write lock for the whole call), so the driver,
    if it is alive, cannot split them either."""
    return bytes(STOP_PADDING) + drive_direct(0, 0)


def drive(velocity: float, radius: int) -> bytes:
    """Drive (137): a velocity (mm/s, -500..500) along a radius (mm, -2000..2000, or 32767 /
    32768 straight, -1 clockwise / 1 counter-clockwise in place)."""
    v = check_velocity("velocity", velocity)
    radius = int(radius)
    if not (abs(radius) <= MAX_RADIUS or radius in (RADIUS_STRAIGHT, 32768)):
        raise ValueError(f"radius must be in -{MAX_RADIUS}..{MAX_RADIUS} mm or 32767/32768, "
                         f"got {radius}")
    return bytes([Opcode.DRIVE]) + _int16(v) + _int16(radius)


def leds(bits: int, power_colour: int, power_intensity: int) -> bytes:
    """LEDs (139): the LED bits (debris 1, spot 2, dock 4, check robot 8), the power LED's
    colour (0 green .. 255 red) and intensity (0 off .. 255)."""
    return bytes([Opcode.LEDS, _byte("LED bits", bits), _byte("power colour", power_colour),
                  _byte("power intensity", power_intensity)])


def song(number: int, notes: Sequence[tuple[int, int]]) -> bytes:
    """Song (140): song `number` (0..4) of up to 16 (MIDI note 31..127, duration in 1/64 s)."""
    if not 0 <= int(number) <= 4:
        raise ValueError(f"song number must be 0..4, got {number}")
    if not 1 <= len(notes) <= 16:
        raise ValueError(f"a song has 1..16 notes, got {len(notes)}")
    out = [Opcode.SONG, int(number), len(notes)]
    for note, duration in notes:
        out += [_byte("note", note), _byte("duration", duration)]
    return bytes(out)


def play(number: int) -> bytes:
    """Play (141) song `number`."""
    if not 0 <= int(number) <= 4:
        raise ValueError(f"song number must be 0..4, got {number}")
    return bytes([Opcode.PLAY, int(number)])


def sensors(packet_id: int) -> bytes:
    """Sensors (142): ask once for one packet (or group)."""
    expand([packet_id])
    return bytes([Opcode.SENSORS, _byte("packet id", packet_id)])


def _id_list(opcode: int, ids: Sequence[int]) -> bytes:
    expand(ids)
    if len(ids) > 255:
        raise ValueError(f"at most 255 packet ids, got {len(ids)}")
    return bytes([opcode, len(ids), *(_byte("packet id", i) for i in ids)])


def query_list(ids: Sequence[int]) -> bytes:
    """Query List (149): ask once for the listed packets, answered in that order."""
    return _id_list(Opcode.QUERY_LIST, ids)


def stream(ids: Sequence[int]) -> bytes:
    """Stream (148): send the listed packets every 15 ms (an empty list stops the stream)."""
    return _id_list(Opcode.STREAM, ids)


def pause_resume_stream(resume: bool) -> bytes:
    """Pause/Resume Stream (150): 0 pauses, 1 resumes (the packet list is kept)."""
    return bytes([Opcode.PAUSE_RESUME_STREAM, 1 if resume else 0])


# -- sensor data ---------------------------------------------------------------------------------
def encode_values(ids: Iterable[int], values: dict[int, int]) -> bytes:
    """The data bytes of a Sensors / Query List reply: each packet's value, in order."""
    return b"".join(PACKETS[i].encode(values[i]) for i in expand(ids))


def decode_values(ids: Iterable[int], data: bytes | bytearray) -> dict[str, int]:
    """The packets of a Sensors / Query List reply, by name (ValueError on a wrong length)."""
    ids = expand(ids)
    if len(data) != data_size(ids):
        raise ValueError(f"a reply to packets {list(ids)} has {data_size(ids)} bytes, "
                         f"got {len(data)}")
    out: dict[str, int] = {}
    offset = 0
    for packet_id in ids:
        packet = PACKETS[packet_id]
        out[packet.name] = packet.decode(data[offset:offset + packet.size])
        offset += packet.size
    return out


def checksum(data: bytes | bytearray) -> int:
    """The byte that makes the low 8 bits of ``sum(data) + checksum`` zero."""
    return (-sum(data)) & 0xFF


def frame_length(ids: Sequence[int]) -> int:
    """The ``n`` byte of a stream frame of `ids` (each id byte plus its data bytes)."""
    return sum(1 + PACKETS[i].size for i in expand(ids))


def encode_stream_frame(ids: Sequence[int], values: dict[int, int]) -> bytes:
    """A whole stream frame ``[19][n][id][data]...[checksum]`` (what the robot sends).

    Groups are sent as the group id followed by its packets' data (spec, "Stream")."""
    body = bytearray()
    for packet_id in ids:
        body.append(packet_id)
        body += encode_values([packet_id], values)
    n = len(body)
    if n > 255:
        raise ValueError(f"a stream frame holds at most 255 bytes, these packets take {n}")
    frame = bytearray([STREAM_HEADER, n]) + body
    frame.append(checksum(frame))
    return bytes(frame)


@dataclass
class SensorFrame:
    """One decoded stream frame: packet values by name, and the host's receive time."""

    values: dict[str, int]
    time: float
    index: int = 0

    def __getitem__(self, name: str) -> int:
        return self.values[name]


@dataclass
class StreamParser:
    """Decodes the stream of packets `ids` from bytes fed in any pieces.

    ``feed(data, now)`` returns the frames completed by `data`. Statistics: ``frames``
    (accepted), ``discarded`` (bytes skipped while searching for a frame), ``bad_frames``
    (candidates with the right header and length whose ids or checksum were wrong).
    """

    ids: Sequence[int]
    max_buffer: int = 4096
    frames: int = 0
    discarded: int = 0
    bad_frames: int = 0
    _buffer: bytearray = field(default_factory=bytearray)

    def __post_init__(self) -> None:
        self.ids = tuple(int(i) for i in self.ids)
        expand(self.ids)
        self._n = frame_length(self.ids)
        if self._n > 255:
            raise ValueError(f"a stream frame holds at most 255 bytes, these packets take "
                             f"{self._n}")
        self._size = self._n + 3
        # (offset in the frame, packet id) of each id byte, and each group's data run.
        layout: list[tuple[int, int]] = []
        offset = 2
        for packet_id in self.ids:
            layout.append((offset, packet_id))
            offset += 1 + data_size([packet_id])
        self._layout = tuple(layout)

    @property
    def frame_size(self) -> int:
        """Bytes in one frame: header, n, the ids and data, checksum."""
        return self._size

    def feed(self, data: bytes | bytearray, now: float = 0.0) -> list[SensorFrame]:
        self._buffer += data
        out: list[SensorFrame] = []
        buf = self._buffer
        while True:
            start = buf.find(STREAM_HEADER)
            if start < 0:
                self.discarded += len(buf)
                buf.clear()
                break
            if start:
                self.discarded += start
                del buf[:start]
            if len(buf) < 2:
                break
            if buf[1] != self._n:
                self._skip(buf)
                continue
            if len(buf) < self._size:
                break
            candidate = bytes(buf[:self._size])
            if (sum(candidate) & 0xFF
                    or any(candidate[at] != packet_id for at, packet_id in self._layout)):
                self.bad_frames += 1
                self._skip(buf)
                continue
            del buf[:self._size]
            out.append(SensorFrame(self._decode(candidate), now, self.frames))
            self.frames += 1
        if len(buf) > self.max_buffer:   # cannot happen with a bounded frame; a guard
            self.discarded += len(buf)
            buf.clear()
        return out

    def _skip(self, buf: bytearray) -> None:
        self.discarded += 1
        del buf[:1]

    def _decode(self, frame: bytes) -> dict[str, int]:
        values: dict[str, int] = {}
        for at, packet_id in self._layout:
            values.update(decode_values([packet_id], frame[at + 1:at + 1 + data_size([packet_id])]))
        return values


def encoder_delta(new: int, old: int) -> int:
    """The change of a 16-bit encoder counter from `old` to `new`, across a roll-over."""
    return ((int(new) - int(old) + 0x8000) & 0xFFFF) - 0x8000
