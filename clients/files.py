"""Files written so that a reader never sees half of one (the one home of this rule for
clients/ and training/; it needs nothing but the standard library).

Each write goes to ``<name>.partial`` beside the target and is renamed over it: the
rename is atomic on one file system, so a crash leaves the old file or the new one,
and at worst a stray ``.partial`` that nothing reads.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Callable


def write_text_atomic(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary sibling and a rename."""
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def write_json_atomic(path: Path, data: Any, indent: int | None = None,
                      default: Callable[[Any], Any] | None = None) -> Path:
    """``data`` as JSON (with a final newline when indented), written atomically;
    ``default`` as json.dumps takes it, for values JSON has no type for."""
    text = json.dumps(data, indent=indent, default=default)
    return write_text_atomic(path, text + "\n" if indent is not None else text)
