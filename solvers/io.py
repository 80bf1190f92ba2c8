"""Atomic file writes: the data goes to a temporary file (``.tmp-*``) in the target's folder,
which is then renamed over the target, so a reader never sees a half-written file, an
interrupted run leaves the previous version in place, and no temporary file is left behind on an
error. Every file the package writes (JSON, CSV, Markdown, checkpoints, figures, VTK) goes
through here."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable

TMP_PREFIX = ".tmp-"


def _replace_with(path: str, write: Callable[[str], None], suffix: str = "") -> None:
    """Call ``write(tmp)`` on a fresh temporary file beside ``path``, then rename it over
    ``path``; the temporary file is removed on any error."""
    d = os.path.dirname(os.path.abspath(path))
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
