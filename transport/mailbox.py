"""A bounded hand-over from Zenoh's callback threads to a site's loop thread."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class Mailbox(Generic[T]):
    """The newest ``size`` items; a put into a full box drops the oldest and calls ``on_drop``.

    ``deque`` appends and pops are atomic, so the callback thread and the loop need no lock."""

    def __init__(self, size: int, on_drop: Callable[[], None] = lambda: None):
        self._items: deque[T] = deque(maxlen=size)
        self._size = size
        self._on_drop = on_drop

    def put(self, item: T) -> None:
        if len(self._items) == self._size:
            self._on_drop()
        self._items.append(item)

    def drain(self) -> list[T]:
        """Everything put since the last drain, oldest first."""
        items = []
        while self._items:
            items.append(self._items.popleft())
        return items
