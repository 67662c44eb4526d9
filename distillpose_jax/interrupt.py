"""A stop request (SIGTERM) that cannot be lost.

The command line's SIGTERM handler raises ``KeyboardInterrupt`` where the signal lands; when it lands inside a
callback whose exceptions Python ignores (JAX's garbage-collection hook, a ``__del__``), that raise is swallowed
and the run would go on. The handler therefore also records the request here, and the training loop checks it
after every step, so a preempted run always checkpoints and exits.
"""

_requested = False


def request_stop() -> None:
    global _requested
    _requested = True


def stop_requested() -> bool:
    return _requested


def clear() -> None:
    global _requested
    _requested = False
