"""The commands (``bin/*``, ``distillpose-*``): each module parses flags and calls the package.

Importing this package first (every command does, before its own heavy imports such as jax) records a SIGTERM
that arrives during start-up (``interrupt.request_stop``) instead of the default silent exit 143; ``cli.common.run``
then ends the command as the contract says, "interrupted" and exit status 130, before any work. The handler only
records: raising inside an extension module's initialisation can abort the interpreter. Not in a worker process
(``multiprocessing``'s spawn imports the command's module again, as ``__mp_main__``: ``in_worker``):
``Pool.terminate`` stops workers by SIGTERM, and a worker that only recorded it would hang its parent.
"""

import multiprocessing
import signal
import sys
import threading

from distillpose_jax.infra.interrupt import request_stop


def _early_sigterm(signum, frame):
    request_stop()


def in_worker() -> bool:
    """Whether this process is a ``multiprocessing`` worker: started by a parent, or re-importing the parent's main
    module (spawn runs it as ``__mp_main__``, a module of its own; in the parent, importing ``multiprocessing``
    makes ``__mp_main__`` another name of ``__main__``)."""
    main = sys.modules.get("__main__")
    return multiprocessing.parent_process() is not None or sys.modules.get("__mp_main__", main) is not main


if (threading.current_thread() is threading.main_thread() and not in_worker()
        and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL):
    signal.signal(signal.SIGTERM, _early_sigterm)
