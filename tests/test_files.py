"""clients/files.py: a write cut off half-way leaves the old file whole."""

import json
from pathlib import Path

import pytest

from clients.files import write_json_atomic, write_text_atomic


def test_a_write_cut_off_half_way_leaves_the_old_file(tmp_path, monkeypatch):
    target = tmp_path / "summary.json"
    write_json_atomic(target, {"successes": 41}, indent=1)
    assert json.loads(target.read_text()) == {"successes": 41}
    assert target.read_text().endswith("\n")

    real_write = Path.write_text

    def crash_half_way(self, text, *args, **kwargs):
        real_write(self, text[: len(text) // 2], *args, **kwargs)
        raise OSError("disk full")

    monkeypatch.setattr(Path, "write_text", crash_half_way)
    with pytest.raises(OSError, match="disk full"):
        write_json_atomic(target, {"successes": 12, "episodes": 50})
    monkeypatch.undo()
    assert json.loads(target.read_text()) == {"successes": 41}  # never the half-written one

    write_text_atomic(target, "replaced")
    assert target.read_text() == "replaced"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]  # the stray .partial renamed away
