"""The emulator's protocol personalities, by ``drive.protocol`` (:data:`drivers.protocols.PROTOCOLS`)."""

from sim.personalities.base import Personality
from sim.personalities.cia402 import Cia402Personality
from sim.personalities.odrive import ODrivePersonality
from sim.personalities.pme1r import PME1RPersonality

__all__ = [
    "PERSONALITIES",
    "Cia402Personality",
    "ODrivePersonality",
    "PME1RPersonality",
    "Personality",
]

PERSONALITIES: dict[str, type[Personality]] = {
    "pme1r": PME1RPersonality,
    "odrive": ODrivePersonality,
    "cia402": Cia402Personality,
}
