"""Runtime room: message-based threads, ordered start-up and shutdown, take players (no bpy; see docs/runtime.md).

``threads`` is the thread and message framework, ``lifecycle`` the :class:`InitManager`, ``players`` the workers
that sample takes on a clock. Everything is re-exported here: ``from dragonfly_addon.core.runtime import Thread``.
"""

from .lifecycle import InitManager
from .players import PoseData, TakePlayer
from .threads import (
    DEFAULT_PERIOD,
    DEFAULT_STOP_TIMEOUT,
    IDLE_TIMEOUT,
    THREAD,
    CallData,
    FunctionReceiver,
    FunctionWorker,
    Message,
    MessageData,
    PauseData,
    Receiver,
    RegisterReceiverData,
    RegisterWorkerData,
    SleepData,
    State,
    StopData,
    Thread,
    ThreadingError,
    ThreadStats,
    Timer,
    UnregisterReceiverData,
    UnregisterWorkerData,
    WaitForData,
    Worker,
    send,
    wait_for,
)

__all__ = [
    "DEFAULT_PERIOD", "DEFAULT_STOP_TIMEOUT", "IDLE_TIMEOUT", "THREAD", "CallData", "FunctionReceiver",
    "FunctionWorker", "InitManager", "Message", "MessageData", "PauseData", "PoseData", "Receiver",
    "RegisterReceiverData", "RegisterWorkerData", "SleepData", "State", "StopData", "TakePlayer", "Thread",
    "ThreadStats", "ThreadingError", "Timer", "UnregisterReceiverData", "UnregisterWorkerData", "WaitForData",
    "Worker", "send", "wait_for",
]
