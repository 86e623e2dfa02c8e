"""The boards' 32-bit microsecond clock (``board_time_us`` in every state) unwrapped to seconds."""

from __future__ import annotations


class BoardClock:
    """The board's 32-bit µs clock unwrapped to seconds (it wraps every 71.6 min)."""

    def __init__(self) -> None:
        self._last: int | None = None
        self._wraps = 0

    def seconds(self, board_us: int) -> float:
        if self._last is not None and board_us < self._last and self._last - board_us > 1 << 31:
            self._wraps += 1
        self._last = board_us
        return (self._wraps * (1 << 32) + board_us) * 1e-6


__all__ = ["BoardClock"]
