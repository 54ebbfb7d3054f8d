"""Driver for CANopen servo drives with the CiA 402 profile, torque input in Nm (python-canopen).

The drive is a ``canopen.RemoteNode`` (its object dictionary from an EDS) on a ``canopen.Network``
whose frames all pass through this :class:`~drivers.base.Drive`: sent by ``_send`` (counted,
tapped for ``can.log``), received by ``_handle``. The stack's SDO client, PDO maps, EMCY consumer
and NMT master therefore run in the caller's thread; an SDO request waits by pumping the bus.

Configure: NMT pre-operational; SDO reads of the device type 0x1000, identity 0x1018, supported
modes 0x6502, producer heartbeat time 0x1017 and the units (rated torque 0x6076, encoder
resolution 0x608F, position factor 0x6093, velocity factor 0x6096: each overridable); the mode
written to 0x6060 and read back from 0x6061; the PDO mapping written by SDO (RPDO1: controlword
0x6040 and target torque 0x6071; TPDO1 and TPDO2 on every SYNC: statusword 0x6041, position
actual 0x6064, velocity actual 0x606C, torque actual 0x6077; other PDOs disabled); the first
heartbeat awaited; NMT start. An SDO abort, an unsupported mode or a refused mapping is a
:class:`~drivers.base.ConfigureError` naming the object and the abort code; nothing was enabled.

The host is the SYNC master: one SYNC after every input (and one per sample period while not
active), carrying the 1-byte SYNC counter (0x1019 = :data:`~drivers.cia402_setup.SYNC_OVERFLOW`, 0x1006 the cycle period;
a drive without those objects gets SYNCs without a counter). The number of SYNCs sent is the
sample counter, and :class:`~drivers.sync_pairing.SyncPairing` says which SYNC each TPDO set
answers (in turn, from the NMT start; a set lost whole is not seen). The drive sampled at its SYNC (``sample_time`` = counter x
period), and over the cycle the sample ends it held the target torque of the RPDO sent just before
the previous SYNC: the sample carries that as ``applied_input``, so the observer's input is the one
the drive held, whatever tick the host handled the sample in. A set one of whose TPDOs was lost
loses its SYNC's sample.

Activate: the state machine, one transition per sample period, each a controlword in the RPDO
with zero torque: fault reset (where a fault is latched), shutdown, switch on, enable operation.
Deactivate: quick stop, then disable voltage. Faults: the newest EMCY's error code, the
statusword's fault bit (with the EMCY's code, or 0x1000 when none said which), heartbeat loss
(0x8130, the CiA 301 code, after 2.5 producer periods without one).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import can
import canopen
from canopen.emcy import EmcyError
from canopen.pdo import PdoMap
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.base import ACTIVATE_TIMEOUT_S, Drive, Feedback, Lifecycle, require_node_id
from drivers.cia402_options import Cia402Options
from drivers.cia402_profile import (
    EDS_PATH,
    FAULT_BIT,
    MODES,
    SYNC_ID,
    TOWARD_ENABLED,
    TWO_PI,
    Cia402State,
    Controlword,
    cia402_state,
)
from drivers.cia402_sdo import DriveNetwork, PumpedResponses, SdoAccess
from drivers.cia402_setup import Cia402Setup, build_map, check_torque_range
from drivers.errors import CommandRefused, ConfigureError, DecodeError, DriveError
from drivers.sync_pairing import SyncPairing, sync_counter

__all__ = ["GENERIC_FAULT", "HEARTBEAT_LOST", "Cia402Drive"]

#: the host's fault codes where the drive sent none (CiA 301 EMCY codes)
GENERIC_FAULT = 0x1000
HEARTBEAT_LOST = 0x8130
#: sample periods after a fault reset during which the statusword's fault bit is not yet its answer
RESET_GRACE_PERIODS = 10
#: s an SDO request waits for its response (python-canopen's 0.3 s, widened: a drive busy at boot)
SDO_TIMEOUT = 1.0


class _Ids:
    """Which recorded frames are this drive's (replay): NMT, SYNC, its TPDOs, EMCY, heartbeat."""

    def __init__(self, drive: Cia402Drive) -> None:
        self._drive = drive

    def owns(self, message: can.Message) -> bool:
        if message.is_extended_id:
            return False
        drive = self._drive
        return (
            message.arbitration_id in drive._own_ids or message.arbitration_id in drive._tpdo_by_id
        )


class Cia402Drive(Drive):
    """One CiA 402 servo axis in cyclic synchronous or profile torque: input Nm; rad and rad/s."""

    PROTOCOL = "cia402"
    INPUT_UNIT = "Nm"
    INPUT_RANGE = 100.0  # Nm, what the project allows a CiA 402 axis to be commanded
    HIGHEST_NODE_ID = 127
    DBC_PATH = EDS_PATH  # no DBC: the frame layouts are the object dictionary's (its EDS)
    RESETS_LATCHED_FAULTS = True  # the fault reset is a transition of the state machine it walks
    #: the host's, for every node on the bus: NMT (0x000) and SYNC (0x080, the host is the master)
    BUS_WIDE_IDS = frozenset({(0x000, False), (SYNC_ID, False)})

    @classmethod
    def frame_ids(cls, node_id: int) -> frozenset[tuple[int, bool]]:
        """CiA 301's predefined connection set of node ``node_id`` (EMCY, TPDO and RPDO 1-4, SDO,
        heartbeat), and the bus-wide NMT and SYNC."""
        bases = (0x080, 0x180, 0x200, 0x280, 0x300, 0x380, 0x400, 0x480, 0x500, 0x580, 0x600, 0x700)
        return cls.BUS_WIDE_IDS | frozenset((base + node_id, False) for base in bases)

    def __init__(
        self,
        bus_config: Mapping[str, Any] | None = None,
        *,
        bus: can.BusABC | None = None,
        node_id: int = 1,
        input_limit: float,
        sample_period: float = 0.01,
        activate_timeout: float = ACTIVATE_TIMEOUT_S,
        options: Cia402Options | None = None,
    ) -> None:
        super().__init__(
            bus_config,
            bus,
            input_limit=input_limit,
            sample_period=sample_period,
            activate_timeout=activate_timeout,
        )
        require_node_id(node_id, self.HIGHEST_NODE_ID, lowest=1)  # CANopen: 0 is every node
        self.options = options or Cia402Options()
        self.options.check()
        self.node_id = node_id
        self.network = DriveNetwork(self._send)
        eds = self.options.eds or str(EDS_PATH)
        try:
            self.node = canopen.RemoteNode(node_id, eds)
        except (OSError, ValueError, KeyError) as error:
            raise DriveError(
                f"cia402.eds: cannot read {eds}: {type(error).__name__}: {error}"
            ) from None
        self.network.add_node(self.node)
        self.node.sdo.responses = PumpedResponses(self._receive_one)
        self.sdo = SdoAccess(self.node)
        self.node.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT
        self.node.emcy.add_callback(self._on_emcy)
        self.codec = _Ids(self)
        self.identity: dict[str, int] = {}
        self.mode = MODES.get(self.options.mode, MODES["cst"])[0]
        self.rated_torque_nm = self.options.rated_torque_nm or 0.0
        self.position_rad_per_unit = self.options.position_rad_per_unit or 0.0
        self.velocity_rad_s_per_unit = self.options.velocity_rad_s_per_unit or 0.0
        self.heartbeat_timeout: float | None = None  # s, from 0x1017 at configure
        dictionary = self.node.object_dictionary
        self._rpdo = build_map(self.node.rpdo[1], self.options.rpdo, "RPDO1", dictionary)
        self._tpdos = [
            build_map(self.node.tpdo[n + 1], objects, f"TPDO{n + 1}", dictionary)
            for n, objects in enumerate(self.options.tpdo)
        ]
        self._tpdo_by_id = {m.cob_id: m for m in self._tpdos}
        for pdo_map in self._tpdos:
            pdo_map.subscribe()
            pdo_map.add_callback(self._on_tpdo)
        self._own_ids = {0, SYNC_ID, 0x80 + node_id, 0x580 + node_id, 0x700 + node_id}
        self._pairing = SyncPairing()  # the SYNCs sent (recorded ones in a replay), their sets
        self._last_sync_at = -math.inf  # s, host monotonic
        self.sync_overflow = 0  # 0x1019 as configured: 0 while SYNCs carry no counter
        self._last_torque = 0.0  # Nm, the target of the newest RPDO sent (or recorded)
        self._parts: dict[int, int] = {}  # object index -> raw value, of the set being received
        self._parts_stamp = 0.0  # wall-clock s of its first TPDO
        self._parts_last = -1  # the position in ``_tpdos`` of its newest TPDO
        self._last_counter: int | None = None
        self._statusword: int | None = None
        self._emcy_code: int | None = None
        self._code_before_reset: int | None = None  # a fault's code while a reset's outcome is due
        self._fresh_from = 0  # the first SYNC whose statusword counts (after a fault reset)
        self._reset_grace_until = (
            0.0  # s, monotonic: a fault shown before then may predate the reset
        )
        self._heartbeat_at: float | None = None
        self._nmt_state: str | None = None
        self._controlword = int(Controlword.DISABLE_VOLTAGE)
        self._uploaded: dict[tuple[int, int], int] = {}  # expedited SDO upload responses seen
        self._frame_stamp = 0.0  # wall-clock stamp of the frame being handled
        if self.rated_torque_nm:
            self._check_torque_range()

    @classmethod
    def options_for(cls, config: Any) -> dict[str, Any]:
        """``drive.cia402`` of a run config as the driver's options."""
        return {"options": config.drive.cia402.options()}

    # --- facts --------------------------------------------------------------------------------
    @property
    def statusword(self) -> int | None:
        """The newest statusword (0x6041), None before the first."""
        return self._statusword

    @property
    def syncs_sent(self) -> int:
        return self._pairing.sent

    # --- configure ------------------------------------------------------------------------------
    def _setup(self) -> None:
        try:
            self._configure_node()
        except (SdoAbortedError, SdoCommunicationError) as error:
            raise ConfigureError(self.sdo.failure(error)) from None

    def _configure_node(self) -> None:
        node = self.node
        node.nmt.state = "PRE-OPERATIONAL"
        done = Cia402Setup(
            self.sdo, self.options, self._sample_period, self._input_limit
        ).configure(self._rpdo, self._tpdos)
        self.identity = dict(done.identity)
        self.mode = done.mode
        self.heartbeat_timeout = done.heartbeat_timeout_s
        self.rated_torque_nm = done.rated_torque_nm
        self.position_rad_per_unit = done.position_rad_per_unit
        self.velocity_rad_s_per_unit = done.velocity_rad_s_per_unit
        self.sync_overflow = done.sync_overflow
        self._await_heartbeat(3 * done.heartbeat_ms / 1000.0)
        node.nmt.state = "OPERATIONAL"
        self._nmt_state = "OPERATIONAL"

    def _check_torque_range(self) -> None:
        check_torque_range(self._input_limit, self.rated_torque_nm)

    def reported_identity(self) -> dict[str, Any]:
        """The identity object 0x1018 (vendor id, product code, revision, serial), read at configure."""
        return dict(self.identity)

    def _await_heartbeat(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while self._heartbeat_at is None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ConfigureError(
                    f"configure: no heartbeat (0x{0x700 + self.node_id:03X}) from node "
                    f"{self.node_id} within {timeout:g} s"
                )
            self._receive_one(remaining)

    # --- Drive hooks --------------------------------------------------------------------------
    def _rpdo_frame(self, controlword: int, torque_nm: float) -> can.Message:
        self._controlword = controlword
        self._rpdo[0x6040].raw = controlword
        raw = self._torque_raw(torque_nm)
        self._rpdo[0x6071].raw = raw
        self._last_torque = raw * self.rated_torque_nm / 1000.0
        for variable in self._rpdo:
            if variable.index not in (0x6040, 0x6071):
                variable.raw = 0
        return can.Message(
            arbitration_id=int(self._rpdo.cob_id or 0),
            is_extended_id=False,
            data=bytes(self._rpdo.data),
        )

    def _sync_frame(self) -> can.Message:
        """A SYNC; :meth:`_send` gives it its counter byte as it leaves."""
        return can.Message(arbitration_id=SYNC_ID, is_extended_id=False, data=b"")

    def _units_from_log(self) -> None:
        """Units from the SDO responses of a recorded configure (replay: no SDO is asked)."""
        seen = self._uploaded
        if not self.rated_torque_nm and seen.get((0x6076, 0)):
            self.rated_torque_nm = seen[(0x6076, 0)] / 1000.0
        keys = [(0x608F, 1), (0x608F, 2), (0x6093, 1), (0x6093, 2), (0x6096, 1), (0x6096, 2)]
        if all(seen.get(key) for key in keys):
            per_increment = TWO_PI * seen[(0x608F, 2)] / seen[(0x608F, 1)]
            if not self.position_rad_per_unit:
                self.position_rad_per_unit = per_increment * seen[(0x6093, 1)] / seen[(0x6093, 2)]
            if not self.velocity_rad_s_per_unit:
                self.velocity_rad_s_per_unit = per_increment * seen[(0x6096, 1)] / seen[(0x6096, 2)]

    def _torque_raw(self, torque_nm: float) -> int:
        """Target torque 0x6071 in per mille of the rated torque (int16)."""
        if not self.rated_torque_nm:
            self._units_from_log()
        if not self.rated_torque_nm:
            raise CommandRefused("command refused: the rated torque is not known (configure first)")
        return max(-32768, min(32767, round(torque_nm / self.rated_torque_nm * 1000.0)))

    def wire_value(self, u: float) -> float:
        """``u`` as 0x6071 carries it: whole per mille of the rated torque."""
        return self._torque_raw(u) * self.rated_torque_nm / 1000.0

    def _clear_faults_frame(self) -> can.Message:
        return self._rpdo_frame(Controlword.FAULT_RESET, 0.0)

    def _enable_frames(self) -> list[can.Message]:
        controlword = self._next_controlword()
        fault = self._drive_fault_bits()
        if fault and controlword == Controlword.FAULT_RESET:
            # the next statusword and EMCY say whether it took; a fault that stays keeps its code
            self._code_before_reset = fault
            self._reset_grace_until = time.monotonic() + RESET_GRACE_PERIODS * self._sample_period
            self._fresh_from = (
                self._pairing.sent + 1
            )  # statuswords sampled before the reset's SYNC are stale
            self._statusword = None
            self._emcy_code = None
        return [self._rpdo_frame(controlword, 0.0), self._sync_frame()]

    def _next_controlword(self) -> int:
        """The controlword one transition closer to OPERATION ENABLED from the newest statusword."""
        if self._emcy_code or self._statusword is None:
            state = Cia402State.FAULT if self._emcy_code else None
        else:
            state = cia402_state(self._statusword)
        command = (
            Controlword.DISABLE_VOLTAGE
            if state is None
            else TOWARD_ENABLED.get(state, Controlword.DISABLE_VOLTAGE)
        )
        if command == Controlword.FAULT_RESET and self._controlword == Controlword.FAULT_RESET:
            return (
                Controlword.DISABLE_VOLTAGE
            )  # bit 7 acts on its rising edge: drop it before the next
        return command

    def _disable_frames(self) -> list[can.Message]:
        return [
            self._rpdo_frame(Controlword.QUICK_STOP, 0.0),
            self._sync_frame(),
            self._rpdo_frame(Controlword.DISABLE_VOLTAGE, 0.0),
            self._sync_frame(),
        ]

    def _input_frame(self, u: float) -> can.Message:
        controlword = (
            Controlword.ENABLE_OPERATION
            if self._state is Lifecycle.ACTIVE
            else self._next_controlword()
        )
        return self._rpdo_frame(controlword, u)

    def _send_input(self, u: float) -> None:
        self._send(self._input_frame(u))
        self._send(self._sync_frame())

    def _send(self, frame: can.Message) -> None:
        is_sync = frame.arbitration_id == SYNC_ID and not frame.is_extended_id
        if is_sync:  # the counter byte, as canopen's SyncProducer.transmit(count) writes it
            frame = can.Message(
                arbitration_id=SYNC_ID,
                is_extended_id=False,
                data=sync_counter(self._pairing.sent + 1, self.sync_overflow),
            )
        super()._send(frame)
        if is_sync:
            self._on_sync(time.monotonic(), self.last_sent_stamp)  # the stamp can.log records
        elif frame.arbitration_id == 0x600 + self.node_id:
            self.sdo.last_abort = None
        elif frame.arbitration_id == 0 and not frame.is_extended_id:
            self._on_nmt(bytes(frame.data))

    def read(self) -> Any:
        result = super().read()
        if (
            self._state is Lifecycle.INACTIVE
            and time.monotonic() - self._last_sync_at >= self._sample_period
        ):
            self._send(self._sync_frame())  # feedback flows while no input does
        return result

    def _drive_enabled(self) -> bool:
        return (
            self._statusword is not None
            and cia402_state(self._statusword) is Cia402State.OPERATION_ENABLED
            and self._nmt_state == "OPERATIONAL"
            and not self._drive_fault_bits()
        )

    def _drive_fault_bits(self) -> int | None:
        if self._emcy_code:
            return self._emcy_code
        if self._statusword is not None and self._statusword & FAULT_BIT:
            if self._code_before_reset and time.monotonic() < self._reset_grace_until:
                return 0  # a statusword from before the reset, late (a drive busy at the time)
            return self._code_before_reset or GENERIC_FAULT
        if self._heartbeat_lost():
            return HEARTBEAT_LOST
        if self._statusword is None and self._heartbeat_at is None:
            return None
        return 0

    def _heartbeat_lost(self) -> bool:
        if self.heartbeat_timeout is None or self._heartbeat_at is None:
            return False
        return time.monotonic() - self._heartbeat_at > self.heartbeat_timeout

    def _check_drive_health(self) -> None:
        if self._state is Lifecycle.ACTIVE and (
            self._drive_fault_bits() or not self._drive_enabled()
        ):
            super()._check_drive_health()  # to FAULT, with a generic line replaced here
            self.last_error = self._fault_text()

    def _fault_text(self) -> str:
        if self._emcy_code:
            return f"drive fault: EMCY 0x{self._emcy_code:04X} ({_emcy_text(self._emcy_code)})"
        if self._statusword is not None and self._statusword & FAULT_BIT:
            return (
                f"drive fault: statusword 0x{self._statusword:04X} has the fault bit (no "
                f"EMCY named a code)"
            )
        if self._heartbeat_lost():
            return (
                f"heartbeat lost: none from node {self.node_id} for more than "
                f"{self.heartbeat_timeout:g} s"
            )
        state = None if self._statusword is None else cia402_state(self._statusword)
        shown = "none" if state is None else state.value
        return (
            f"drive left operation enabled: statusword 0x{self._statusword or 0:04X} "
            f"({shown}), NMT {self._nmt_state}"
        )

    def _status_enabled(self, status: int) -> bool:
        return cia402_state(status) is Cia402State.OPERATION_ENABLED

    # --- reception ----------------------------------------------------------------------------
    def ingest(self, message: can.Message, received_at: float) -> None:
        if message.arbitration_id == SYNC_ID and not message.is_extended_id:
            self._on_sync(received_at, float(message.timestamp))  # a recorded SYNC: the host's
            return
        if message.arbitration_id == 0 and not message.is_extended_id:
            self._on_nmt(bytes(message.data))  # a recorded NMT command: the host's
            return
        self._handle(message, received_at)

    def _on_nmt(self, data: bytes) -> None:
        """An NMT command the host sent: after a start the drive answers SYNCs, from the next."""
        if len(data) != 2 or data[1] not in (0, self.node_id):
            return
        self._pairing.nmt(started=data[0] == 0x01)  # stop, pre-operational and resets end it

    def _on_sync(self, at: float, stamp: float) -> None:
        self._pairing.sync(stamp, self._last_torque)
        self._last_sync_at = at

    def _handle(self, message: can.Message, received_at: float) -> None:
        if message.is_extended_id or message.is_remote_frame or message.is_error_frame:
            return
        can_id, data = message.arbitration_id, bytes(message.data)
        if can_id in self._tpdo_by_id:
            pdo_map = self._tpdo_by_id[can_id]
            if len(data) != len(pdo_map.data):
                self._counts["rejected"] += 1
                return
        elif can_id == 0x700 + self.node_id:
            if len(data) != 1:
                self._counts["rejected"] += 1
                return
            self._heartbeat_at = received_at
        elif can_id == 0x80 + self.node_id:
            if len(data) != 8:
                self._counts["rejected"] += 1
                return
        elif can_id == 0x580 + self.node_id:
            if len(data) == 8 and data[0] == 0x80:  # an abort names the object it refused
                self.sdo.last_abort = (
                    int.from_bytes(data[1:3], "little"),
                    data[3],
                    int.from_bytes(data[4:8], "little"),
                )
            elif len(data) == 8 and data[0] & 0xE2 == 0x42:  # an expedited upload: the value read
                size = 4 - (data[0] >> 2 & 3) if data[0] & 0x01 else 4
                key = (int.from_bytes(data[1:3], "little"), data[3])
                self._uploaded[key] = int.from_bytes(data[4 : 4 + size], "little")
        else:
            return
        self._frame_stamp = float(message.timestamp or 0.0)
        self.network.notify(can_id, bytearray(data), received_at)
        if can_id == 0x700 + self.node_id:
            self._nmt_state = self.node.nmt.state
            self._heartbeat = {"nmt_state": data[0] & 0x7F}  # 5 operational, 127 pre-operational

    def _on_emcy(self, entry: EmcyError) -> None:
        self._emcy_code = entry.code if entry.code & 0xFF00 else None  # 0x00xx: error reset

    def _on_tpdo(self, pdo_map: PdoMap) -> None:
        values = {variable.index: int(variable.raw) for variable in pdo_map}
        position = self._tpdos.index(pdo_map)
        if position <= self._parts_last:  # the TPDOs of a set come in order: this starts the next
            if self._parts:  # a set one of whose TPDOs was lost: its SYNC's sample is lost
                self._pairing.answered(self._parts_stamp)
            self._parts = {}
        self._parts_last = position
        if not self._parts:
            self._parts_stamp = self._frame_stamp
        self._parts.update(values)
        if not all(index in self._parts for index in (0x6041, 0x6064, 0x606C)):
            return
        parts, self._parts, self._parts_last = self._parts, {}, -1
        counter = self._pairing.answered(self._parts_stamp)
        # the newest statusword drives the state machine, a repeat's too, unless it was sampled
        # before a fault reset's SYNC
        if (counter if counter is not None else self._last_counter or 0) >= self._fresh_from:
            self._statusword = parts[0x6041]
            if not self._statusword & FAULT_BIT:
                self._code_before_reset = None
        if counter is None:
            self._counts["repeated"] += 1  # no SYNC left for it to answer
            return
        if self._last_counter is not None:
            self._counts["lost"] += counter - self._last_counter - 1
        self._last_counter = counter
        if not (self.position_rad_per_unit and self.velocity_rad_s_per_unit):
            self._units_from_log()
        self._newest = Feedback(
            sample_time=counter * self._sample_period,
            position=parts[0x6064] * self.position_rad_per_unit,
            velocity=parts[0x606C] * self.velocity_rad_s_per_unit,
            counter=counter,
            status=parts[0x6041],
            received_at=pdo_map.timestamp if pdo_map.timestamp is not None else time.monotonic(),
            applied_input=self._pairing.held_target(counter),
        )
        self._new_samples.append(self._newest)
        self._counts["new"] += 1

    def input_value(self, message: can.Message) -> float | None:
        """The torque (Nm) a recorded RPDO of the host commanded, else None."""
        if message.is_extended_id or message.arbitration_id != self._rpdo.cob_id:
            return None
        if len(message.data) != len(self._rpdo.data):
            raise DecodeError(
                f"RPDO 0x{message.arbitration_id:X}: {len(message.data)} bytes, the mapping "
                f"has {len(self._rpdo.data)}"
            )
        if not self.rated_torque_nm:
            self._units_from_log()
        self._rpdo.data = bytearray(message.data)
        self._last_torque = int(self._rpdo[0x6071].raw) * self.rated_torque_nm / 1000.0
        return self._last_torque


def _emcy_text(code: int) -> str:
    return EmcyError(code, 0, b"", 0.0).get_desc() or "no description"
