"""Atomic file writes: the data goes to a temporary file (``.tmp-*``) in the target's folder,
which is then renamed over the target, so a reader never sees a half-written file, an
interrupted run leaves the previous version in place, and no temporary file is left behind on an
error. Every file the package writes (JSON, CSV, Markdown, checkpoints, figures, VTK) goes
through here.

Output folders: ``exclusive_folder`` holds an exclusive lock on a run's output folder
(``LOCK_NAME`` in it, ``filelock``) for the run's lifetime, so that a second run into the same
folder is refused instead of mixing its files with the first one's, and removes the temporary
files a killed run left there (``clean_orphans``)."""

from __future__ import annotations

import errno
import json
import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager

TMP_PREFIX = ".tmp-"
LOCK_NAME = ".lock"


class FolderLockedError(FileExistsError):
    """The output folder is locked by another run."""


class OutputFolderError(OSError):
    """The output folder cannot be created or written."""


def _replace_with(path: str, write: Callable[[str], None], suffix: str = "") -> None:
    """Call ``write(tmp)`` on a fresh temporary file beside ``path``, then rename it over
    ``path``; the temporary file is removed on any error."""
    d = os.path.dirname(os.path.abspath(path))
    if os.path.lexists(d) and not os.path.isdir(d):
        raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), d)
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=TMP_PREFIX, suffix=suffix)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_atomic(path: str, data: bytes | str) -> None:
    """Write ``data`` (bytes, or text as UTF-8) to ``path`` atomically, creating its folder."""
    raw = data.encode() if isinstance(data, str) else data

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            f.write(raw)

    _replace_with(path, write)


def write_json_atomic(path: str, obj, indent: int | None = 1, **kw) -> None:
    """``json.dump`` of ``obj`` to ``path``, atomically."""
    write_atomic(path, json.dumps(obj, indent=indent, **kw))


def save_figure_atomic(fig, path: str, **kw) -> None:
    """Write a matplotlib figure to ``path`` atomically (the format from its extension)."""
    _replace_with(path, lambda tmp: fig.savefig(tmp, **kw),
                  suffix=os.path.splitext(path)[1] or ".png")


def clean_orphans(folder: str) -> list[str]:
    """Remove the temporary files (``TMP_PREFIX``) that an atomic write killed midway left in
    ``folder`` (not in its subfolders); returns their names. Call it only while holding the
    folder's lock (``exclusive_folder`` does), or it may remove another run's file in the
    middle of its write."""
    removed = []
    try:
        names = os.listdir(folder)
    except FileNotFoundError:
        return removed
    for name in sorted(names):
        p = os.path.join(folder, name)
        if name.startswith(TMP_PREFIX) and os.path.isfile(p) and not os.path.islink(p):
            try:
                os.unlink(p)
                removed.append(name)
            except FileNotFoundError:
                pass
    return removed


@contextmanager
def exclusive_folder(path: str) -> Iterator[str]:
    """Create the output folder ``path`` if needed and hold an exclusive lock on it (the file
    ``LOCK_NAME`` in it, ``filelock.FileLock`` with timeout 0) until the block ends; removes
    the orphaned temporary files of an earlier, killed run (``clean_orphans``) once the lock is
    held. Raises ``FolderLockedError`` (a ``FileExistsError``) naming the folder when another
    run (another process, or another lock object of this one) holds it, and
    ``OutputFolderError`` (an ``OSError``) when the folder cannot be created or written (below
    a regular file, read-only). A folder the block created and left empty (a run that failed
    before writing anything) is removed again. The lock is released by the operating system
    when the process dies, so a killed run does not block the next one."""
    from filelock import FileLock, Timeout

    folder = os.path.abspath(path)
    created = not os.path.isdir(folder)
    lock_path = os.path.join(folder, LOCK_NAME)
    if os.path.lexists(folder) and not os.path.isdir(folder):
        raise OutputFolderError(f"output folder {path!r}: exists and is not a folder")
    try:
        os.makedirs(folder, exist_ok=True)
        lock = FileLock(lock_path, timeout=0)
        lock.acquire()
    except Timeout:
        raise FolderLockedError(f"output folder {path!r} is in use by another run (it holds "
                                f"the lock {lock_path!r}): wait for that run to end or choose "
                                "another --out") from None
    except OSError as exc:
        raise OutputFolderError(f"output folder {path!r}: cannot create or write it "
                                f"({exc.strerror or exc})") from exc
    try:
        clean_orphans(folder)
        yield folder
    finally:
        try:
            if created and set(os.listdir(folder)) <= {LOCK_NAME}:
                os.unlink(lock_path)  # while holding it: a waiting run fails, a new one
                os.rmdir(folder)  # creates its own lock file and so keeps the folder
        except OSError:
            pass
        lock.release()


def is_interrupt(exc: BaseException) -> bool:
    """True for a KeyboardInterrupt, also one that compiled code re-raised as another exception
    (numba's dispatcher: "SystemError: ... returned a result with an exception set"), which
    keeps the KeyboardInterrupt as its cause or context."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


@contextmanager
def user_interrupts() -> Iterator[None]:
    """Re-raise as KeyboardInterrupt a Ctrl-C that a numba kernel turned into a SystemError, so
    that the code that saves on Ctrl-C sees it."""
    try:
        yield
    except SystemError as exc:
        if is_interrupt(exc):
            raise KeyboardInterrupt from exc
        raise
