"""A stop request (SIGTERM or Ctrl-C) that cannot be lost.

The command line's handler of both (``cli.common.STOP_SIGNALS``) raises ``KeyboardInterrupt`` where the signal
lands; when it lands inside a callback whose exceptions Python ignores (JAX's garbage-collection hook, a
``__del__``), that raise is swallowed and the run would go on. The handler therefore also records the request here,
and the training loop checks it after every step, so a preempted run always checkpoints and exits. Inside
``deferred()`` the handler only records the request: a training step donates the old state's buffers to the new one,
and a ``KeyboardInterrupt`` between the two would leave the loop holding deleted arrays, nothing to checkpoint (seen
under load as "Array has been deleted" and exit 1 instead of 130 with a checkpoint).
"""

import contextlib

_requested = False
_deferring = 0
_final = 0


def request_stop() -> None:
    global _requested
    _requested = True


def stop_requested() -> bool:
    return _requested


def clear() -> None:
    global _requested
    _requested = False


@contextlib.contextmanager
def deferred():
    """A block a SIGTERM or Ctrl-C must not interrupt: the handler records the request (``deferring``), and the
    caller checks ``stop_requested`` after the block."""
    global _deferring
    _deferring += 1
    try:
        yield
    finally:
        _deferring -= 1


def deferring() -> bool:
    return _deferring > 0


@contextlib.contextmanager
def final_writes():
    """The writes a stopped run still makes (an interrupted training's last checkpoint): ``check_write`` lets
    them through."""
    global _final
    _final += 1
    try:
        yield
    finally:
        _final -= 1


def check_write() -> None:
    """Before a write is made visible (``atomic.commit``): where a stop was requested and swallowed (a
    KeyboardInterrupt raised inside a garbage-collection callback or a ``__del__`` is only printed), the command goes
    on without knowing; it must not then replace outputs, so the write is refused as the interrupt it is."""
    if _requested and not _final:
        raise KeyboardInterrupt
