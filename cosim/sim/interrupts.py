"""SIGINT and SIGTERM as every command and loop of the co-simulation treats them."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM (kill, a batch system's stop) raises KeyboardInterrupt in the block, as Ctrl-C
    does, once (a second one is ignored while the clean-up runs). Signal handlers can only be
    set from the main thread: elsewhere the block runs as it is."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # one is enough: let the clean-up run
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextmanager
def interrupts_kept() -> Iterator[threading.Event]:
    """An event set by every SIGINT while the block runs (the handler before it still runs
    too). CasADi's IPOPT interface catches the KeyboardInterrupt raised inside its callbacks
    and returns a failed solve ("NonIpopt_Exception_Thrown"): the run went on to exit 0 with
    its trajectory changed from that step. Off the main thread (a Dask worker's) signals
    cannot be caught: the event stays clear."""
    event = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield event
        return
    before = signal.getsignal(signal.SIGINT)

    def handler(signum: int, frame: Any) -> None:
        event.set()
        if callable(before):
            before(signum, frame)
        elif before != signal.SIG_IGN:
            signal.default_int_handler(signum, frame)

    signal.signal(signal.SIGINT, handler)
    try:
        yield event
    finally:
        signal.signal(signal.SIGINT, before)
