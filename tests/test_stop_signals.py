"""A stop signal is never lost: its SystemExit may be dropped by Python, the signal is still known."""

from __future__ import annotations

import gc
import signal
import weakref

import pytest

from crowdgrasp.stop_signals import StopSignals


class _Thing:
    pass


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the dropped exit, on purpose
def test_a_signal_whose_exit_python_dropped_is_still_received() -> None:
    previous = signal.getsignal(signal.SIGUSR1)
    told: list[int] = []
    stops = StopSignals(on_signal=told.append)  # e.g. a threading.Event that the workers watch
    stops.install(signal.SIGUSR1)
    try:
        thing = _Thing()
        # the handler runs inside a weakref callback, where Python prints and drops its exception
        keep = weakref.ref(thing, lambda _: signal.raise_signal(signal.SIGUSR1))
        del thing
        gc.collect()
        assert keep() is None and stops.received == signal.SIGUSR1  # the code went on: the exit was dropped
        assert told == [signal.SIGUSR1]  # what the hook set holds all the same
        with pytest.raises(SystemExit) as stopped:
            stops.exit_if_received()
        assert stopped.value.code == 128 + signal.SIGUSR1
    finally:
        signal.signal(signal.SIGUSR1, previous)


def test_a_signal_in_plain_code_exits_at_once() -> None:
    previous = signal.getsignal(signal.SIGUSR1)
    stops = StopSignals()
    stops.install(signal.SIGUSR1)
    try:
        with pytest.raises(SystemExit) as stopped:
            signal.raise_signal(signal.SIGUSR1)
        assert stopped.value.code == 128 + signal.SIGUSR1
    finally:
        signal.signal(signal.SIGUSR1, previous)
