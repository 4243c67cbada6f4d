import os

# Offscreen MuJoCo rendering through EGL (Mesa llvmpipe on CPU-only machines).
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ.get("PYTEST_XDIST_WORKER"):
    # One compute thread per worker (and per process a test starts): with `-n 2` on two
    # cores, two workers of two threads each would spend their time waiting for each other.
    os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402

#: fixtures of session scope whose users must share one worker under `--dist loadgroup`,
#: or each worker builds its own copy (an export is 20-30 s)
SHARED_GROUPS = {"exported": "exports"}


def pytest_collection_modifyitems(config, items):
    """Keep each test module on one pytest-xdist worker under `--dist loadgroup` (its
    module-scoped fixtures are then built once), and every module that uses a shared
    session fixture in that fixture's group. A test's own `xdist_group` mark wins.

    Marked on every run: collection happens in the workers, whose options say
    `dist = "no"` whatever the controller was given, so a check of the distribution mode
    here would leave every worker's items unmarked. Other modes ignore the mark, and
    pyproject.toml registers it for runs without xdist."""
    by_module: dict[str, str] = {}
    for item in items:
        module = item.nodeid.split("::", 1)[0]
        for fixture, group in SHARED_GROUPS.items():
            if fixture in getattr(item, "fixturenames", ()):
                by_module[module] = group
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            module = item.nodeid.split("::", 1)[0]
            item.add_marker(pytest.mark.xdist_group(by_module.get(module, module)))


@pytest.fixture(scope="session")
def exported(tmp_path_factory):
    """``exported(pooling, stage, head, prefix=True)``: a small real policy and its
    bundle, exported once per test session (tests/helpers/exports.py)."""
    from helpers.exports import exporter

    return exporter(tmp_path_factory.mktemp)
