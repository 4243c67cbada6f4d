"""Which code trained a run: recorded at every start and resume of a training, so that a
comparison whose runs were trained (or resumed) by different code can say so.

The digest covers the sources that decide what a run computes and how it is evaluated
(``model/``, ``training/``, and ``clients/``, whose rotations, layouts, camera geometry
and simulator the data path and evaluation use); two runs are trained by one version
when their digests agree. The git commit, where the package runs from its own checkout,
only says where to find those sources. Nothing here fails a training: an unreadable file or a missing git gives a
smaller record, not an error."""

from __future__ import annotations

import functools
import hashlib
import subprocess
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
# The packages whose sources decide what a training computes and how it is evaluated.
SOURCE_PACKAGES = ("model", "training", "clients")


def source_digest(root: Path = ROOT, packages: tuple[str, ...] = SOURCE_PACKAGES) -> str:
    """SHA-256 over the ``.py`` files of ``packages``: their paths and bytes, in path order."""
    digest = hashlib.sha256()
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            digest.update(rel.encode() + b"\0")
            try:
                digest.update(path.read_bytes())
            except OSError:
                digest.update(b"<unreadable>")
            digest.update(b"\0")
    return digest.hexdigest()


def _git(root: Path, *args: str) -> str | None:
    try:
        # no optional locks: a status must not take the index lock from a pull or commit beside it
        done = subprocess.run(["git", "--no-optional-locks", "-C", str(root), *args], capture_output=True,
                              text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


@functools.lru_cache(maxsize=1)
def code_version() -> dict[str, Any]:
    """``{"source_sha256", "git_commit", "git_dirty"}`` of the code running now (the git
    fields are None unless the package runs from the root of its own checkout, not, say,
    from an install inside another project's tree). Computed once per process."""
    top = _git(ROOT, "rev-parse", "--show-toplevel")
    commit = _git(ROOT, "rev-parse", "HEAD") if top and Path(top).resolve() == ROOT else None
    dirty = None
    if commit is not None:
        status = _git(ROOT, "status", "--porcelain", "--", *SOURCE_PACKAGES)
        dirty = None if status is None else bool(status)
    return {"source_sha256": source_digest(), "git_commit": commit, "git_dirty": dirty}


def short(version: dict[str, Any]) -> str:
    """A human-sized name of a code version: ``<source digest>`` (``@<commit>[+changes]``,
    for finding it; the digest alone says whether two versions are the same)."""
    name = str(version.get("source_sha256", "?"))[:12]
    if version.get("git_commit"):
        name += f"@{str(version['git_commit'])[:9]}{'+changes' if version.get('git_dirty') else ''}"
    return name


def cpu_model() -> str:
    """The CPU's model name as the kernel reports it (``?`` where it does not)."""
    return _cpuinfo_field("model name") or "?"


def cpu_description() -> str:
    """The CPU model and its wide-vector units, on which a step's time depends:
    ``AMD EPYC (avx2, avx512f, avx512_bf16)``."""
    flags = (_cpuinfo_field("flags") or "").split()
    units = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags]
    return f"{cpu_model()} ({', '.join(units) or 'no AVX2'})"


def bf16_units() -> list[str]:
    """The CPU's native bfloat16 units (``avx512_bf16``, ``amx_bf16``); empty where
    bfloat16 arithmetic would be emulated."""
    flags = (_cpuinfo_field("flags") or "").split()
    return [f for f in ("avx512_bf16", "amx_bf16") if f in flags]


def _cpuinfo_field(name: str) -> str | None:
    try:
        with open("/proc/cpuinfo") as f:
            return next((line.split(":", 1)[1].strip() for line in f if line.split(":", 1)[0].strip() == name), None)
    except OSError:
        return None
