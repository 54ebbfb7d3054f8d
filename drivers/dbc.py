"""Frame encoding and decoding through cantools for one DBC file and one node.

The DBC files describe node 0; a node's ids are the DBC ids plus ``node_offset`` (PME1R: ``node_id``,
ODrive CANSimple: ``node_id << 5``). Every decode either returns signals or raises
:class:`drivers.base.DecodeError`.
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import ClassVar

import can
import cantools
from cantools.database.can import Message as DbcMessage
from cantools.database.errors import Error as CantoolsError

from drivers.errors import DecodeError, DriveError

__all__ = ["DbcCodec", "Signals"]

Signals = dict[str, float | int]


class DbcCodec:
    """cantools encode/decode of one DBC's messages, shifted to one node's ids."""

    #: accept data shorter than the DBC's length, down to the bytes its signals span (zero-padded):
    #: protocols whose hosts send 4-byte frames where the DBC says 8 (ODrive); exact otherwise
    ACCEPT_SHORT = False

    def __init__(self, path: str | Path, node_offset: int = 0) -> None:
        self.database = _parsed(Path(path))
        self.node_offset = int(node_offset)
        #: accepted data lengths, bytes: (shortest, longest)
        self.lengths: dict[str, tuple[int, int]] = {
            m.name: (signal_bytes(m) if self.ACCEPT_SHORT else m.length, m.length)
            for m in self.database.messages
        }
        self._by_name: dict[str, DbcMessage] = {m.name: m for m in self.database.messages}
        #: per message, every signal's (name, lowest, highest): its DBC range, +-inf where the DBC
        #: gives none (read once: cantools computes a signal's minimum and maximum on each access)
        self._ranges: dict[str, tuple[tuple[str, float, float], ...]] = {
            m.name: tuple(
                (
                    s.name,
                    -math.inf if s.minimum is None else s.minimum,
                    math.inf if s.maximum is None else s.maximum,
                )
                for s in m.signals
            )
            for m in self.database.messages
        }
        #: per plain message (no multiplexer, no container), its signals' names: a strict encode of
        #: exactly these names, every value a number in range, cannot fail cantools' checks
        self._plain: dict[str, frozenset[str]] = {
            m.name: frozenset(s.name for s in m.signals)
            for m in self.database.messages
            if not m.is_container and not m.is_multiplexed()
        }
        self._by_id: dict[tuple[int, bool], DbcMessage] = {
            (self._node_id_of(m), m.is_extended_frame): m for m in self.database.messages
        }
        #: per message whose signals are all little-endian (no multiplexer, no container): its
        #: unpacking without cantools' bitstruct round trip (:class:`_LittleEndianLayout`)
        self._layouts: dict[str, _LittleEndianLayout] = {
            m.name: _LittleEndianLayout(m)
            for m in self.database.messages
            if m.name in self._plain and _LittleEndianLayout.fits(m)
        }

    def _node_id_of(self, message: DbcMessage) -> int:
        # Sim-only frames on extended ids are not node-shifted: one id per bus, addressed by a signal.
        return (
            message.frame_id if message.is_extended_frame else message.frame_id + self.node_offset
        )

    def frame_id(self, name: str) -> int:
        """This node's arbitration id of message ``name``."""
        return self._node_id_of(self._by_name[name])

    @property
    def ids(self) -> frozenset[tuple[int, bool]]:
        """(arbitration id, extended) of every frame of this node."""
        return frozenset(self._by_id)

    def owns(self, message: can.Message) -> bool:
        """True if ``message`` has the id of one of this node's frames."""
        return (message.arbitration_id, bool(message.is_extended_id)) in self._by_id

    def name_of(self, message: can.Message) -> str | None:
        found = self._by_id.get((message.arbitration_id, bool(message.is_extended_id)))
        return None if found is None else found.name

    def encode(
        self, name: str, signals: Mapping[str, float | int], *, strict: bool = True
    ) -> can.Message:
        """A frame of message ``name``; ``strict`` rejects values outside the DBC ranges (DriveError)."""
        message = self._by_name[name]
        values = dict(signals)
        try:
            if strict and not self._passes_strict(name, values):
                # cantools' own checks word the error (they read each range on every call)
                data = message.encode(values, scaling=True, strict=True)
            else:
                data = message.encode(values, scaling=True, strict=False)
        except CantoolsError as error:
            raise DriveError(f"encode {name}: {error}") from None
        return can.Message(
            arbitration_id=self._node_id_of(message),
            is_extended_id=message.is_extended_frame,
            data=data,
            dlc=len(data),
        )

    def _passes_strict(self, name: str, values: dict[str, float | int]) -> bool:
        """True if cantools' strict encode would accept ``values``: exactly the message's signals,
        each a number within its DBC range (False: let cantools decide and word the error)."""
        if self._plain.get(name) != values.keys():
            return False
        for signal, lowest, highest in self._ranges[name]:
            value = values[signal]
            if not (isinstance(value, int | float) and lowest <= value <= highest):
                return False
        return True

    def decode(self, frame: can.Message, *, check_ranges: bool = True) -> tuple[str, Signals]:
        """``(message name, signals)`` of a frame of this node, or :class:`DecodeError`.

        Checked: known id, data frame, a length in :attr:`lengths`, cantools decode, and with
        ``check_ranges`` every value finite and inside its DBC range (the emulator decodes unchecked
        to flag bad commands).
        """
        message = self._by_id.get((frame.arbitration_id, bool(frame.is_extended_id)))
        if message is None:
            raise DecodeError(f"id 0x{frame.arbitration_id:x}: not a frame of this node")
        if frame.is_error_frame or frame.is_remote_frame:
            raise DecodeError(f"{message.name}: not a data frame")
        data: bytes | bytearray = frame.data
        shortest, longest = self.lengths[message.name]
        if not shortest <= len(data) <= longest:
            expected = f"{longest}" if shortest == longest else f"{shortest}..{longest}"
            raise DecodeError(f"{message.name}: {len(data)} data bytes, expected {expected}")
        if len(data) < message.length:
            data = bytes(data).ljust(message.length, b"\x00")  # bytes beyond every signal: zero
        layout = self._layouts.get(message.name)
        if layout is not None:
            signals = layout.decode(data)
        else:
            try:
                decoded = message.decode(
                    bytes(data),
                    decode_choices=False,
                    scaling=True,
                    allow_truncated=False,
                    allow_excess=False,
                )
            except CantoolsError as error:
                raise DecodeError(f"{message.name}: {error}") from None
            # numbers only: decode_choices=False, and no DBC here has multiplexed or container
            # frames; the values as cantools scales them: ints stay ints (fault bits are masked)
            signals = dict(decoded)  # type: ignore[arg-type]
        if check_ranges:
            for name, lowest, highest in self._ranges[message.name]:
                value = signals[name]
                # inside the range and finite: passes check_value (its slack only widens the range)
                if not (lowest <= value <= highest and math.isfinite(value)):
                    check_value(
                        message.name,
                        name,
                        value,
                        None if lowest == -math.inf else lowest,
                        None if highest == math.inf else highest,
                    )
        return message.name, signals


class _LittleEndianLayout:
    """One message's unpacking, for a message whose signals are all little-endian: each raw value
    as cantools' bitstruct unpacks it (an integer of the signal's bits, sign-extended if signed; a
    byte-aligned IEEE float), scaled by the signal's own cantools conversion. Equal to cantools'
    decode (``tests/test_dbc_codec.py`` compares them over every message of every DBC shipped), at
    a fraction of its cost: a decode is on every sample's path.
    """

    _FLOATS: ClassVar[Mapping[int, str]] = {32: "<f", 64: "<d"}  # bits: IEEE single, double

    @classmethod
    def fits(cls, message: DbcMessage) -> bool:
        return all(
            s.byte_order == "little_endian"
            and (not s.is_float or (s.length in cls._FLOATS and s.start % 8 == 0))
            for s in message.signals
        )

    def __init__(self, message: DbcMessage) -> None:
        # in the message's signal order, as cantools' dict: (name, float layout or None, shift,
        # mask, sign bit, scaling); a float's layout reads at byte ``shift``
        self._fields = tuple(
            (
                s.name,
                struct.Struct(self._FLOATS[s.length]) if s.is_float else None,
                s.start // 8 if s.is_float else s.start,
                (1 << s.length) - 1,
                1 << (s.length - 1) if s.is_signed and not s.is_float else 0,
                s.conversion.raw_to_scaled,
            )
            for s in message.signals
        )

    def decode(self, data: bytes | bytearray) -> Signals:
        """The message's signals of ``data`` (exactly the message's length), scaled."""
        bits = int.from_bytes(data, "little")
        signals: Signals = {}
        for name, layout, shift, mask, sign, scaled in self._fields:
            if layout is not None:
                raw = layout.unpack_from(data, shift)[0]
            else:
                raw = (bits >> shift) & mask
                if raw & sign:
                    raw -= sign << 1
            signals[name] = scaled(raw, False)  # type: ignore[assignment]  # numbers only
        return signals


def _parsed(path: Path) -> cantools.database.can.Database:
    """The CAN database of a DBC file, parsed once per file content (several drives and every log
    of a batch replay share it; cantools' messages are not changed by encoding or decoding)."""
    try:
        stat = path.stat()
    except OSError as error:
        raise DriveError(f"{path}: {error.strerror or error}") from None
    return _parse(str(path.resolve()), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=16)
def _parse(path: str, mtime_ns: int, size: int) -> cantools.database.can.Database:
    database = cantools.database.load_file(path, strict=True)
    if not isinstance(database, cantools.database.can.Database):
        raise DriveError(f"{path}: not a CAN database")
    return database


def signal_bytes(message: DbcMessage) -> int:
    """The data bytes ``message``'s signals span (little-endian signals; 0 for none)."""
    return max((math.ceil((s.start + s.length) / 8) for s in message.signals), default=0)


def check_value(
    message: str, signal: str, value: float, minimum: float | None, maximum: float | None
) -> None:
    """Raise :class:`DecodeError` unless ``value`` is finite and within [minimum, maximum]."""
    if not math.isfinite(value):
        raise DecodeError(f"{message}.{signal}: non-finite value {value!r}")
    # Scaled integers decode with float rounding (raw * 0.01): allow a part in 1e9 of slack.
    slack = 1e-9 * max(1.0, abs(value))
    if (minimum is not None and value < minimum - slack) or (
        maximum is not None and value > maximum + slack
    ):
        raise DecodeError(f"{message}.{signal}: {value!r} outside [{minimum}, {maximum}]")
