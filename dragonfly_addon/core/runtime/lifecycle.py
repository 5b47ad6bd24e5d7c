"""Ordered start and shutdown of runtime parts (threads, or anything with ``start()`` / ``stop()``)."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Self

from .threads import DEFAULT_STOP_TIMEOUT, State, Thread

logger = logging.getLogger("dragonfly.runtime")


@dataclass
class _Part:
    name: str
    start: Callable[[], Any] | None
    stop: Callable[..., Any] | None
    is_thread: bool = False
    started: bool = False
    obj: Any = None


class InitManager:
    """Start parts in the order they were added and stop them in reverse, so what others depend on lives longest.

    A part is a :class:`Thread` or any object with ``start()`` and ``stop()``; or pass ``start=``/``stop=``
    callables. A failing start stops what already started (reverse order) and re-raises. :meth:`stop` never
    raises: a failing or overrunning part is logged and reported in the return value, and the others still stop.
    """

    def __init__(self, name: str = "runtime"):
        self.name = name
        self._parts: list[_Part] = []
        self._lock = threading.Lock()

    def add(self, part: Any = None, name: str | None = None, *, start: Callable[[], Any] | None = None,
            stop: Callable[..., Any] | None = None) -> Any:
        """Add ``part`` (or a start/stop pair); it starts after every part added before it. Returns ``part``."""
        if part is not None:
            start = start or getattr(part, "start", None)
            stop = stop or getattr(part, "stop", None)
        label = name or getattr(part, "name", None) or getattr(start, "__name__", None) or f"part {len(self._parts)}"
        with self._lock:
            self._parts.append(_Part(str(label), start, stop, isinstance(part, Thread), obj=part))
        return part

    def remove(self, part: Any) -> None:
        """Forget ``part`` without stopping it (for a part its owner already stopped)."""
        with self._lock:
            self._parts = [p for p in self._parts if p.obj is not part]

    def prune(self) -> None:
        """Forget the threads that have already ended."""
        with self._lock:
            self._parts = [p for p in self._parts
                           if not (p.is_thread and p.started and p.obj.state is State.STOPPED and not p.obj.is_alive)]

    @property
    def names(self) -> list[str]:
        return [p.name for p in self._parts]

    def start(self) -> None:
        """Start, in order, every part not yet started."""
        for part in list(self._parts):
            if part.started:
                continue
            try:
                if part.start is not None:
                    part.start()
            except Exception:
                logger.exception("%s: %s failed to start; stopping what started", self.name, part.name)
                self.stop()
                raise
            part.started = True

    def stop(self, timeout: float = DEFAULT_STOP_TIMEOUT) -> list[str]:
        """Stop every started part in reverse order, waiting up to ``timeout`` s for each thread; returns the names
        that failed or overran (so the whole shutdown is bounded by ``timeout`` times the number of threads)."""
        failed = []
        with self._lock:
            parts = self._parts
            self._parts = []
        for part in reversed(parts):
            if not part.started or part.stop is None:
                continue
            try:
                if part.is_thread:
                    ended = part.stop(timeout=timeout)
                else:
                    ended = part.stop()
                if ended is False:
                    failed.append(part.name)
            except Exception:
                logger.exception("%s: %s failed to stop", self.name, part.name)
                failed.append(part.name)
        return failed

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
