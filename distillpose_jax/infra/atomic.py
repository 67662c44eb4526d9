"""Atomic file writes: every file the project writes goes through here.

A writer gets a temporary path in the destination's folder (same file system, so the final rename is
atomic), writes it completely, and ``commit`` flushes it to disk and renames it over the destination. A
failed write (a full disk, a file-size limit, an exception, a kill) leaves the previous file as it was and
no temporary behind (except after ``kill -9``: a ``.NAME.tmp-*`` file, never read by anything). The error
is re-raised as an ``OSError`` whose ``filename`` is the destination, so the command line prints one line
naming it (``cli.common``).

Why not ``tempfile`` alone: its files live elsewhere by default (a rename across file systems is a copy),
and the error would name the temporary.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import secrets
import shutil
import signal
import socket
import threading
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from distillpose_jax.infra import interrupt
from distillpose_jax.infra.errors import ConfigError


def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}")


def commit(tmp: Path, path: Path) -> None:
    """fsync ``tmp`` and rename it over ``path`` (the one step that makes a write visible); after a stop request
    (``interrupt.check_write``) a KeyboardInterrupt instead, ``path`` untouched."""
    interrupt.check_write()
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (ending in ``suffix``, for writers that pick a format by it);
    on a clean exit it replaces ``path``, on any error it is removed and ``path`` is untouched. A ``path`` that is
    a symbolic link is written through: the file it names is replaced, the link kept; errors name ``path``."""
    given = Path(path)
    path = Path(os.path.realpath(given)) if given.is_symlink() else given
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_name(path)
    tmp = tmp.with_name(tmp.name + suffix)
    try:
        yield tmp
        commit(tmp, path)
    except OSError as e:
        _remove(tmp)
        if e.filename == str(given):
            raise
        raise OSError(e.errno, e.strerror or os.strerror(e.errno or errno.EIO), str(given)) from e
    except BaseException:
        _remove(tmp)
        raise


def partial_dir(out: Path) -> Path:
    """This process's folder beside ``out`` to build a whole folder (or a file set) in before renaming it into
    place: ``OUT.partial-HOST-PID``. Several processes may build the same ``out`` at once (the hosts of a
    multi-host run, parallel workers on one cache); each has its own, the first rename wins."""
    return out.with_name(f"{out.name}.partial-{socket.gethostname()}-{os.getpid()}")


def remove_dead_partials(out: Path) -> None:
    """Remove the ``partial_dir`` folders of ``out`` that this host's interrupted builds left (their process is
    gone); another host's, or a running process's, are left alone."""
    prefix = f"{out.name}.partial-{socket.gethostname()}-"
    for d in out.parent.glob(prefix + "*") if out.parent.is_dir() else ():
        pid = d.name[len(prefix):]
        if pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(d, ignore_errors=True)


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """SIGINT and SIGTERM held back (delivered when the block ends) for the few system calls that must not be
    split, such as ``replace_dir``'s two renames; a no-op off the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def replace_dir(partial: Path, out: Path) -> Path:
    """Put the finished folder ``partial`` (``partial_dir(out)``) at ``out``, replacing a previous ``out`` whole:
    a reader sees the old folder or the new one, never a mix. Two renames with SIGINT and SIGTERM deferred
    between them, then the old folder is removed; one left by a SIGKILL between the renames is put back by
    ``restore_dir``."""
    partial, out = Path(partial), Path(out)
    old = out.with_name(f"{out.name}.previous-{os.getpid()}")
    with signals_deferred():
        if out.exists():
            os.rename(out, old)
        os.rename(partial, out)
    shutil.rmtree(old, ignore_errors=True)
    return out


def restore_dir(out: Path) -> None:
    """Where ``out`` is missing because a ``replace_dir`` was killed between its renames, its previous folder
    goes back; leftover previous folders beside a present ``out`` are removed."""
    out = Path(out)
    previous = sorted(out.parent.glob(f"{out.name}.previous-*")) if out.parent.is_dir() else []
    if previous and not out.exists():
        os.rename(previous.pop(), out)
    for d in previous:
        shutil.rmtree(d, ignore_errors=True)


OUTPUT_MARK = ".distillpose-output"  # in every folder written whole by a command: which command wrote it


def check_output_folder(out: Path, command: str, inputs=(), owned=None) -> Path:
    """``out`` (a symbolic link resolved) where a command may replace it whole: missing, empty, or its own previous
    output (``OUTPUT_MARK`` naming ``command``, or, for folders written before the mark, every entry a name
    ``owned`` accepts); not one of ``inputs``, inside one or holding one. Else a ``ConfigError`` naming it."""
    given = Path(out)
    out = given.resolve() if given.is_symlink() else given
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{given}: exists and is not a folder; give a folder to write")
    here = out.resolve()
    for src in inputs:
        if src is None:
            continue
        src = Path(src).resolve()
        if here == src or src in here.parents or here in src.parents:
            raise ConfigError(f"{given}: the output folder would {'be' if here == src else 'hold' if here in src.parents else 'lie inside'} "
                              f"the input {src}; give a folder of its own")
    if out.is_dir() and any(out.iterdir()):
        mark = out / OUTPUT_MARK
        ours = mark.is_file() and mark.read_text().strip() == command
        if not ours and not (owned is not None and all(owned(p.name) for p in out.iterdir())):
            raise ConfigError(f"{given}: exists and holds files {('bin/' + command) if command else 'this command'} did "
                              "not write; give a new or empty folder (nothing was changed)")
    return out


@contextlib.contextmanager
def whole_folder(out: Path, command: str = "", inputs=(), owned=None, commit_with=None) -> Iterator[Path]:
    """A folder to build a command's several-file output in (``atomic.partial_dir``), put at ``out`` whole when the
    block ends cleanly (``atomic.replace_dir``); on an error, or a SIGTERM whose KeyboardInterrupt was swallowed
    during the work, ``out`` is left as it was and the partial folder removed. Never destroys what it did not
    write: an ``out`` that holds anything but a previous output of ``command`` (its ``OUTPUT_MARK``), or that is
    one of ``inputs``, lies inside one or holds one, is refused before any work (``check_output_folder``, with
    ``owned``); a symbolic link is followed (the folder it names is replaced, the link kept). ``commit_with``: a
    write that belongs with the folder (a report's JSON beside its plots), made with the rename, SIGINT and
    SIGTERM deferred between them."""
    out = check_output_folder(out, command, inputs, owned)
    restore_dir(out)
    remove_dead_partials(out)
    partial = partial_dir(out)
    shutil.rmtree(partial, ignore_errors=True)
    try:
        partial.mkdir(parents=True)
        (partial / OUTPUT_MARK).write_text(f"{command}\n")
        yield partial
        if interrupt.stop_requested():
            raise KeyboardInterrupt
        with signals_deferred():
            if commit_with is not None:
                commit_with()
            replace_dir(partial, out)
    except OSError as e:  # named as the user knows it: the output, not the folder it was built in
        for attr in ("filename", "filename2"):
            name = getattr(e, attr, None)
            if isinstance(name, str) and name.startswith(str(partial)):
                setattr(e, attr, str(out) + name[len(str(partial)):])
        raise
    finally:
        shutil.rmtree(partial, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _remove(tmp: Path) -> None:
    with contextlib.suppress(OSError):
        tmp.unlink()


def write_bytes(path, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
    return Path(path)


def write_text(path, text: str) -> Path:
    return write_bytes(path, text.encode())


def write_json(path, obj: Any, **kw) -> Path:
    """JSON with a final newline; NaN and infinities are refused (``ValueError``) rather than written as the
    non-standard ``NaN`` / ``Infinity``."""
    return write_text(path, json.dumps(obj, allow_nan=False, **kw) + "\n")


def savez(path, **arrays) -> Path:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    return Path(path)


def savetxt(path, array, **kw) -> Path:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savetxt(f, array, **kw)
    return Path(path)


def savefig(fig, path, **kw) -> Path:
    """A matplotlib figure, in the format of ``path``'s suffix."""
    path = Path(path)
    with atomic_path(path, path.suffix) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or None, **kw)
    return path


def imwrite(path, image, params=None) -> Path:
    """An image encoded by OpenCV in memory (format by suffix, ``params`` as ``cv2.imwrite``'s) and written as
    bytes: ``cv2.imwrite`` reports success when its last flush fails (a file-size limit cut PNGs short), a
    Python write raises; an encoding OpenCV refuses is an error naming the file."""
    import cv2

    path = Path(path)
    ok, buf = cv2.imencode(path.suffix, image, list(params or []))
    if not ok:
        raise OSError(errno.EIO, "OpenCV could not encode the image", str(path))
    with atomic_path(path, path.suffix) as tmp:
        with open(tmp, "wb") as f:
            f.write(buf.tobytes())
    return path


def preallocate(path: str | os.PathLike, size: int) -> None:
    """Reserve ``size`` bytes for a file about to be memory-mapped: a full disk is then an ``ENOSPC`` here
    instead of a SIGBUS (Bus error) at the first page written."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        if hasattr(os, "posix_fallocate"):
            os.posix_fallocate(fd, 0, max(int(size), 1))
        else:  # pragma: no cover - not Linux
            os.ftruncate(fd, size)
    finally:
        os.close(fd)
