"""The table of drive protocols: every protocol's driver class, by its config name.

Each class states its facts once (``INPUT_UNIT``, ``INPUT_RANGE``, ``HIGHEST_NODE_ID``,
``DBC_PATH``: see :class:`drivers.base.Drive`); the run config, the emulator, the rig and the
service look them up here. A new protocol is its driver module, its emulator personality and one
entry in :data:`PROTOCOLS`.
"""

from __future__ import annotations

from drivers.base import Drive
from drivers.cia402 import Cia402Drive
from drivers.errors import DriveError
from drivers.odrive import ODriveDrive
from drivers.pme1r import PME1RDrive

__all__ = ["PROTOCOLS", "check_node_id", "protocol"]

#: driver classes by ``drive.protocol``
PROTOCOLS: dict[str, type[Drive]] = {
    cls.PROTOCOL: cls for cls in (PME1RDrive, ODriveDrive, Cia402Drive)
}


def protocol(name: str) -> type[Drive]:
    """The driver class of protocol ``name``; :class:`DriveError` names the known ones."""
    try:
        return PROTOCOLS[name]
    except (KeyError, TypeError):
        raise DriveError(
            f"protocol: unknown protocol {name!r} (known: {', '.join(PROTOCOLS)})"
        ) from None


def check_node_id(name: str, node_id: int, field: str = "node_id") -> None:
    """Raise ``ValueError`` naming ``field`` and the range when ``node_id`` does not fit protocol
    ``name``."""
    cls = protocol(name)
    lowest, highest = cls.LOWEST_NODE_ID, cls.HIGHEST_NODE_ID
    if not lowest <= node_id <= highest:
        raise ValueError(f"{field}: {name} node ids are {lowest}..{highest}, got {node_id}")
