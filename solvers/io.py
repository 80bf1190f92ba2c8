"""Atomic file writes: the data goes to a temporary file (``.tmp-*``) in the target's folder,
which is then renamed over the target, so a reader never sees a half-written file, an
interrupted run leaves the previous version in place, and no temporary file is left behind on an
error. Every file the package writes (JSON, CSV, Markdown, checkpoints, figures, VTK) goes
through here.

Output folders: ``exclusive_folder`` holds an exclusive lock on a run's output folder
(``LOCK_NAME`` in it, ``filelock``) for the run's lifetime, so that a second run into the same
folder is refused instead of mixing its files with the first one's. ``run_folder`` adds the
run-folder format on top: a marker (``RUN_MARKER``: the run's kind and the manifest of what it
writes), so that a run writes only into a new or empty folder or its own run folder, and
removes the temporary files a killed run left there (``clean_orphans``)."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import stat
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager

__all__ = ["FolderLockedError", "ForeignFolderError", "LOCK_NAME", "OutputFolderError",
           "RUN_FORMAT", "RUN_MARKER", "SHOWN_NAMES", "TMP_PREFIX", "UnsafeFileError",
           "check_output_file", "clean_orphans", "complete_dir", "exclusive_folder",
           "is_interrupt", "read_json", "read_regular_file", "read_run_marker",
           "replace_atomic", "replace_dir_atomic", "run_folder", "save_figure_atomic",
           "sha256_file", "user_interrupts", "write_atomic", "write_json_atomic"]

TMP_PREFIX = ".tmp-"
LOCK_NAME = ".lock"
RUN_MARKER = ".micropump-run.json"  # what makes a folder a run folder, and of which kind
RUN_FORMAT = "micropump-run-v1"
SHOWN_NAMES = 8  # file names listed in a refusal before "..."


class FolderLockedError(FileExistsError):
    """The output folder is locked by another run."""


class OutputFolderError(OSError):
    """The output folder cannot be created or written."""


class ForeignFolderError(FileExistsError):
    """The output folder holds files that are not this kind of run's, or already a run."""


def _check_path(path: str) -> None:
    if not isinstance(path, (str, os.PathLike)) or not os.fspath(path):
        raise ValueError(f"output path {path!r}: empty (give a file or folder name)")


def replace_atomic(path: str, write: Callable[[str], None], suffix: str = "") -> None:
    """Call ``write(tmp)`` on a fresh temporary file beside ``path``, then rename it over
    ``path``; the temporary file is removed on any error. ``suffix``: the temporary file's
    extension, for writers that add one to a name without it (stable-baselines3's ``save``
    adds ``.zip``). An error without a file name (a full disk: ``[Errno 28]``) is re-raised
    naming ``path``. Every writer of the package goes through here (``write_atomic``,
    ``save_figure_atomic``, the models and statistics of ``agents.rl``)."""
    _check_path(path)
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
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.filename is None and exc.errno is not None:
            raise OSError(exc.errno, exc.strerror or os.strerror(exc.errno), path) from exc
        raise


def replace_dir_atomic(path: str, write: Callable[[str], None]) -> None:
    """Call ``write(tmp)`` on a fresh temporary folder beside ``path`` (``.tmp-*``), then swap
    it in for the folder ``path``: the old folder is renamed to ``PATH.old`` first and removed
    once the new one is in place. A stop at any moment leaves a complete folder at ``path``,
    or (between the two renames) at ``PATH.old``: ``complete_dir`` finds it."""
    _check_path(path)
    path = os.path.abspath(path)
    d = os.path.dirname(path)
    os.makedirs(d, exist_ok=True)
    tmp = tempfile.mkdtemp(dir=d, prefix=TMP_PREFIX)
    old = path + ".old"
    try:
        write(tmp)
        if os.path.isdir(path):
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def complete_dir(path: str, is_complete: Callable[[str], bool]) -> str | None:
    """The folder that ``replace_dir_atomic(path, ...)`` left complete: ``path``, else
    ``PATH.old`` (a stop between its renames), else None."""
    for p in (path, path + ".old"):
        if os.path.isdir(p) and is_complete(p):
            return p
    return None


def sha256_file(path: str) -> str:
    """The SHA-256 of a file's bytes (hex): what a saved checkpoint's record holds, so that a
    truncated or replaced file is told from the one that was saved."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check_output_file(path: str, option: str) -> str:
    """Refuse, before any work, an output file that could not be written: an empty name, a
    folder, a path below a regular file, a folder that is not writable. ``option`` names the
    parameter in the message. Returns ``path``."""
    if not isinstance(path, (str, os.PathLike)) or not os.fspath(path):
        raise ValueError(f"{option}={path!r}: empty (give a file name)")
    full = os.path.abspath(path)
    if os.path.isdir(full):
        raise ValueError(f"{option}={path}: is a folder (give a file name)")
    d = os.path.dirname(full)
    while not os.path.lexists(d):
        d = os.path.dirname(d)
    if not os.path.isdir(d):
        raise ValueError(f"{option}={path}: {d} is not a folder")
    try:  # a real write, which os.access does not predict for root or on read-only mounts
        fd, probe = tempfile.mkstemp(dir=d, prefix=TMP_PREFIX)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"{option}={path}: cannot write in {d} "
                         f"({exc.strerror or exc})") from None
    return path


class UnsafeFileError(ValueError):
    """A file that is not a regular file of plausible size (a symbolic link, a device, a FIFO,
    one past its limit), or not the one its record names (another SHA-256)."""


def _file_kind(mode: int) -> str:
    for test, name in ((stat.S_ISLNK, "symbolic link"), (stat.S_ISDIR, "folder"),
                       (stat.S_ISCHR, "character device"), (stat.S_ISBLK, "block device"),
                       (stat.S_ISFIFO, "FIFO"), (stat.S_ISSOCK, "socket")):
        if test(mode):
            return name
    return "special file"


def read_regular_file(path: str, limit: int, sha256: str | None = None,
                      record: str | None = None, root: str | None = None) -> bytes:
    """The bytes of ``path`` once it is known to be a regular file (``os.lstat``: not a
    symbolic link, device, FIFO or socket) of at most ``limit`` bytes, reached from the folder
    ``root`` (when given) through no symbolic link, and, with ``sha256``, the file of that
    SHA-256 that ``record`` (the file that lists it) names; else ``UnsafeFileError`` naming
    it. Opened without following a link and without blocking (a FIFO or link swapped in after
    the check is seen by ``fstat``), and read only up to the limit, so an endless or huge file
    costs nothing; the bytes hashed are the bytes returned. The one reader of the files of a
    folder someone else handed in (docs/reliability.md, the threat model)."""
    if root is not None:
        rel = os.path.relpath(os.path.abspath(path), os.path.abspath(root))
        if rel == os.pardir or rel.startswith(os.pardir + os.sep):
            raise UnsafeFileError(f"{path!r}: outside the folder {root!r}")
        here = os.path.abspath(root)
        for part in rel.split(os.sep)[:-1]:
            here = os.path.join(here, part)
            if os.path.islink(here):
                raise UnsafeFileError(f"{path!r}: {here!r} is a symbolic link, not a folder "
                                      "of the run: refused")
    try:
        st = os.lstat(path)
    except OSError as exc:
        raise UnsafeFileError(f"{path!r}: unreadable ({type(exc).__name__}: "
                              f"{exc.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise UnsafeFileError(f"{path!r}: a {_file_kind(st.st_mode)}, not a regular file: "
                              "refused" + (" (a run's files are its own)"
                                           if stat.S_ISLNK(st.st_mode) else ""))
    if st.st_size > limit:
        raise UnsafeFileError(f"{path!r}: {st.st_size} bytes, over the limit of {limit} for "
                              "this file: refused")
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        raise UnsafeFileError(f"{path!r}: unreadable ({type(exc).__name__}: "
                              f"{exc.strerror})") from None
    with os.fdopen(fd, "rb") as f:
        now = os.fstat(f.fileno())
        if not stat.S_ISREG(now.st_mode) or (now.st_ino, now.st_dev) != (st.st_ino, st.st_dev):
            raise UnsafeFileError(f"{path!r}: replaced while it was opened: refused")
        data = f.read(limit + 1)
    if len(data) > limit:
        raise UnsafeFileError(f"{path!r}: over the limit of {limit} bytes for this file: "
                              "refused")
    digest = hashlib.sha256(data).hexdigest() if sha256 is not None else None
    if digest != sha256:
        raise UnsafeFileError(f"{path!r}: its SHA-256 differs from the one {record!r} lists "
                              f"({digest[:12]}... against {sha256[:12]}...: another run's model "
                              "or file? a truncated or replaced one): refused")
    return data


def write_atomic(path: str, data: bytes | str) -> None:
    """Write ``data`` (bytes, or text as UTF-8) to ``path`` atomically, creating its folder."""
    raw = data.encode() if isinstance(data, str) else data

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            f.write(raw)

    replace_atomic(path, write)


def read_json(path: str):
    """The JSON document in ``path``; ValueError naming the file and why it could not be read
    (missing, unreadable, not JSON)."""
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path!r}: unreadable ({type(exc).__name__}: {exc})") from None


def write_json_atomic(path: str, obj, indent: int | None = 1, **kw) -> None:
    """``json.dump`` of ``obj`` to ``path``, atomically."""
    write_atomic(path, json.dumps(obj, indent=indent, **kw))


def save_figure_atomic(fig, path: str, **kw) -> None:
    """Write a matplotlib figure to ``path`` atomically (the format from its extension)."""
    replace_atomic(path, lambda tmp: fig.savefig(tmp, **kw),
                  suffix=os.path.splitext(path)[1] or ".png")


def clean_orphans(folder: str) -> list[str]:
    """Remove the temporary files and folders (``TMP_PREFIX``) that an atomic write killed
    midway left in ``folder`` (not in its subfolders); returns their names. Call it only on a
    run folder while holding its lock (``run_folder`` does), or it may remove another run's
    file in the middle of its write, or a user's own file."""
    removed = []
    try:
        names = os.listdir(folder)
    except FileNotFoundError:
        return removed
    for name in sorted(names):
        p = os.path.join(folder, name)
        if not name.startswith(TMP_PREFIX) or os.path.islink(p):
            continue
        try:
            if os.path.isdir(p):
                shutil.rmtree(p)
            else:
                os.unlink(p)
            removed.append(name)
        except FileNotFoundError:
            pass
    return removed


_HELD: set = set()  # (folder, thread) pairs whose lock this process holds (exclusive_folder)


@contextmanager
def exclusive_folder(path: str) -> Iterator[str]:
    """Create the output folder ``path`` if needed and hold an exclusive lock on it (the file
    ``LOCK_NAME`` in it, ``filelock.FileLock`` with timeout 0) until the block ends. Raises
    ``FolderLockedError`` (a ``FileExistsError``) naming the folder when another
    run (another process, or another lock object of this one) holds it, and
    ``OutputFolderError`` (an ``OSError``) when the folder cannot be created or written (below
    a regular file, read-only). A folder the block created and left empty (a run that failed
    before writing anything) is removed again. The lock is released by the operating system
    when the process dies, so a killed run does not block the next one. Re-entrant in one
    thread: a block inside another block on the same folder (the library's run folder inside
    the command layer's hold, ``micropump_env.cli.contract``) shares its lock."""
    import threading

    from filelock import FileLock, Timeout

    _check_path(path)
    folder = os.path.abspath(path)
    key = (folder, threading.get_ident())
    if key in _HELD:  # this thread holds it already: the outer block keeps the lock
        yield folder
        return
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
                                "another out=") from None
    except OSError as exc:
        raise OutputFolderError(f"output folder {path!r}: cannot create or write it "
                                f"({exc.strerror or exc})") from exc
    _HELD.add(key)
    try:
        yield folder
    finally:
        _HELD.discard(key)
        try:
            left = set(os.listdir(folder))
            if created and left <= {LOCK_NAME, RUN_MARKER}:
                if RUN_MARKER in left:
                    os.unlink(os.path.join(folder, RUN_MARKER))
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


def _names(names) -> str:
    names = sorted(names)
    shown = ", ".join(names[:SHOWN_NAMES])
    return shown + (f", ... ({len(names)} in all)" if len(names) > SHOWN_NAMES else "")


def read_run_marker(folder: str) -> dict | None:
    """The marker record of a run folder (``RUN_MARKER``: format, kind, manifest), or None
    when ``folder`` has none; ValueError for a damaged one."""
    path = os.path.join(folder, RUN_MARKER)
    if not os.path.isfile(path):
        return None
    try:
        with open(path) as f:
            mark = json.load(f)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path!r}: damaged run marker ({type(exc).__name__})") from None
    if not isinstance(mark, dict) or mark.get("format") != RUN_FORMAT or \
            not isinstance(mark.get("kind"), str):
        raise ValueError(f"{path!r}: not a micropump run marker ({RUN_FORMAT})")
    return mark


@contextmanager
def run_folder(path: str, kind: str, manifest: Sequence[str], new: bool = True,
               adopt: Callable[[str], bool] | None = None, what: str = "run",
               hint: str = "choose another out=",
               may_replace: Sequence[str] = ()) -> Iterator[str]:
    """The output folder of a run of ``kind`` (``"cmaes"``, ``"sb3"``, ...), held locked
    (``exclusive_folder``) for the block. A run writes only into a new folder, an empty one,
    or its own run folder: one with the marker ``RUN_MARKER`` of the same ``kind``, written
    when the run takes the folder, which lists the run's ``manifest`` (the names it writes,
    a trailing ``/`` for a subfolder). Refused with ``ForeignFolderError`` naming the files:
    a folder with files and no marker (the user's own files), a marker of another kind, and,
    for a ``new`` run, a run folder that already holds a run (``what``, ``hint``: the words
    of that message), apart from the names in ``may_replace`` (what an interrupted run of
    this kind leaves for the next one to start over). ``new=False`` (a resume): the folder
    must be a run folder of ``kind``, or an unmarked one that ``adopt(folder)`` recognizes
    as written by an earlier version (it is then marked). Temporary files that an
    interrupted write left (``.tmp-*``) are removed from a run folder and its manifest's
    subfolders once the lock is held, never from a folder that is not a run folder."""
    def refuse_foreign(folder: str) -> None:
        held = [n for n in os.listdir(folder) if n not in (LOCK_NAME, RUN_MARKER)]
        if held and not (not new and adopt is not None and adopt(folder)):
            raise ForeignFolderError(
                f"output folder {path!r} holds files that no micropump {kind} run wrote "
                f"({_names(held)}); a run writes only into a new or empty folder or its own "
                "run folder: choose another out=")

    _check_path(path)
    if os.path.isdir(path) and read_run_marker(path) is None:
        refuse_foreign(path)  # before the lock file is added to the user's folder
    with exclusive_folder(path) as folder:
        mark = read_run_marker(folder)
        if mark is None:
            refuse_foreign(folder)  # again under the lock: the folder may have changed
            if not new and set(os.listdir(folder)) <= {LOCK_NAME}:
                raise ValueError(f"resume={path}: no {what} to continue (an empty folder)")
            mark = {"format": RUN_FORMAT, "kind": kind, "manifest": list(manifest),
                    "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
            write_json_atomic(os.path.join(folder, RUN_MARKER), mark)
        elif mark["kind"] != kind:
            raise ForeignFolderError(f"output folder {path!r} holds a micropump "
                                     f"{mark['kind']} run, not a {kind} one: choose another out=")
        for sub in ["", *(m for m in manifest if m.endswith("/"))]:
            # a subfolder that is a symbolic link leads out of the run: nothing removed there
            if not os.path.islink(os.path.join(folder, sub.rstrip("/"))):
                clean_orphans(os.path.join(folder, sub))
        held = [n for n in os.listdir(folder)
                if n not in (LOCK_NAME, RUN_MARKER, *may_replace)]
        if new and held:
            raise ForeignFolderError(f"{path!r} already holds a {what} ({_names(held)}): "
                                     f"{hint}")
        yield folder
