"""When each sample was taken, on the host's clock: its frame's bus stamp less the frame's own delay.

A drive samples on its own clock (``sample_time`` = counter x period) and its frame reaches the bus
some time later: the drive's processing, the frames queued before it (the last of six nodes that
answer one instant leaves about a millisecond after the first), an emulator that serves its joints
in turn. ``stamp - sample_time`` is then a constant offset plus that delay, and its least value
over the recent samples is the offset plus the least delay. Dating each sample at ``sample_time``
plus that least takes the delay's variation out of the time a command answers it (its least part
stays: nothing on the host can see it). The window follows a slow drift between the two clocks; a
jump of more than ``reset_s`` (the drive's counter started again) starts the window again.

Pure: numbers in, numbers out (docs/several-drives.md, the six-joint demo's bias).
"""

from __future__ import annotations

from collections import deque

__all__ = ["SampleDating"]


class SampleDating:
    """The least ``stamp - sample_time`` of the last ``window`` samples, as a sliding minimum."""

    def __init__(self, window: int = 200, reset_s: float = 1.0) -> None:
        if window < 1:
            raise ValueError(f"window must be at least 1 sample, got {window}")
        self.window = window
        self.reset_s = reset_s
        # (index, offset), offsets increasing from the front: the front is the window's least
        self._offsets: deque[tuple[int, float]] = deque()
        self._index = 0

    def date(self, sample_time: float, stamp: float) -> float:
        """The host time (s, the stamps' clock) the sample of drive time ``sample_time`` (s) was
        taken, from the stamp (s) of its frame."""
        offset = stamp - sample_time
        offsets = self._offsets
        if offsets and abs(offset - offsets[0][1]) > self.reset_s:
            offsets.clear()
        while offsets and offsets[-1][1] >= offset:
            offsets.pop()
        offsets.append((self._index, offset))
        if offsets[0][0] <= self._index - self.window:
            offsets.popleft()
        self._index += 1
        return sample_time + offsets[0][1]
