"""Take players: workers that sample a take on a clock and send the poses as messages."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from ..sampling import compile_take
from .threads import Message, MessageData, Thread, Timer, Worker


@dataclass(slots=True)
class PoseData(MessageData):
    """A sampled local pose of ``take`` at ``time`` (s): what a playback worker sends to a pose receiver."""

    time: float
    pose: Any  # LocalPose
    take: str = ""


class TakePlayer(Worker):
    """Samples ``take`` on ``skeleton`` once per update at the clock's time and sends :class:`PoseData`.

    ``clock()`` gives the playback time in seconds (for example ``Timer().since_start``); ``times`` instead plays a
    fixed sequence and then returns False. Register it in a worker thread; poses go to ``receiver`` on ``target``.
    """

    def __init__(self, take, skeleton, target: Thread, receiver: int, clock: Callable[[], float] | None = None,
                 times: Sequence[float] | None = None, speed: float = 1.0, name: str = "take player"):
        self.compiled = compile_take(take, skeleton)
        self.take = take
        self.target = target
        self.receiver = receiver
        self.clock = clock or Timer().since_start
        self.times = None if times is None else list(times)
        self.speed = speed
        self.name = name
        self.sent = 0

    def update(self) -> bool:
        if self.times is not None:
            if self.sent >= len(self.times):
                return False
            t = float(self.times[self.sent])
        else:
            t = self.clock() * self.speed
        pose = self.compiled.sample(t)
        self.target.send(Message(self.receiver, PoseData(t, pose, self.take.name), self.target))
        self.sent += 1
        return True
