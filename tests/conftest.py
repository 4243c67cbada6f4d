import os

# Offscreen MuJoCo rendering through EGL (Mesa llvmpipe on CPU-only machines).
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def exported(tmp_path_factory):
    """``exported(pooling, stage, head, prefix=True)``: a small real policy and its
    bundle, exported once per test session (tests/helpers/exports.py)."""
    from helpers.exports import exporter

    return exporter(tmp_path_factory.mktemp)
