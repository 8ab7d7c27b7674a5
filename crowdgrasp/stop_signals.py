"""SIGTERM and SIGINT as a ``SystemExit`` that cannot be lost.

A long-running command stops on a signal by raising ``SystemExit`` from its handler, so that its
``finally`` clean-up runs. But Python drops an exception raised by a signal handler when the signal
lands while a weakref callback, a finaliser or an import lock's callback is running ("Exception ignored
in: ..."): the command then carries on as if no signal had come. So the handler also records the
signal, and the command's long waits look at ``received``.
"""

from __future__ import annotations

import signal
from collections.abc import Callable
from types import FrameType


class StopSignals:
    """Installs handlers that record the signal and raise ``SystemExit(128 + signum)``.

    ``on_signal(signum)`` runs first: what it sets (a threading.Event the workers watch) takes effect
    even when the ``SystemExit`` is dropped."""

    def __init__(self, on_signal: Callable[[int], None] | None = None) -> None:
        self.received: int | None = None
        self.on_signal = on_signal

    def install(self, *signums: signal.Signals) -> None:
        for signum in signums:
            signal.signal(signum, self._handle)

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.received = signum
        if self.on_signal is not None:
            self.on_signal(signum)
        raise SystemExit(128 + signum)

    def exit_if_received(self) -> None:
        """Raise the ``SystemExit`` of a signal whose own one was dropped."""
        if self.received is not None:
            raise SystemExit(128 + self.received)
