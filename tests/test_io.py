"""Atomic writes: the target is replaced whole or not at all."""

import json
import os
from pathlib import Path

import pytest

from solvers.io import write_atomic, write_json_atomic


def test_write_json_atomic_replaces_and_creates_folders(tmp_path):
    path = tmp_path / "a" / "b.json"
    write_json_atomic(str(path), {"x": 1})
    write_json_atomic(str(path), {"x": 2})
    assert json.loads(Path(path).read_text()) == {"x": 2}
    assert os.listdir(path.parent) == ["b.json"]  # no temporary file left


def test_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "c.json"
    write_atomic(str(path), "old")
    with pytest.raises(TypeError):
        write_json_atomic(str(path), {"x": object()})  # not serializable: fails before writing
    with pytest.raises(TypeError):
        write_atomic(str(path), 12345)  # fails while writing
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["c.json"]
