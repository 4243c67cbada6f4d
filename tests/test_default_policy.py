"""The shipped default bundle is a trained policy: served for real and driven by the
simulator client over Zenoh, it lifts the cube (issue 20's quickstart promise)."""

import json

import pytest

from clients.sim import cli
from service.config import DEFAULT_BUNDLE_DIR
from service.testing import RunningServer

# starts simulators, servers, trainings or exports: left out of `pytest -m "not slow"`
pytestmark = pytest.mark.slow

# Seeds outside every range in docs/results.md; a fixed noise stream makes the run
# repeatable (the outcome then depends on the seed and the model only).
SEED_START = 610_000
NOISE_STREAM = 7


def test_default_bundle_is_trained_and_its_provenance_is_recorded():
    m = json.loads((DEFAULT_BUNDLE_DIR / "manifest.json").read_text())
    assert m["trained"] is True
    prov = m["provenance"]
    assert prov["dataset"]["demos"] >= 50 and len(prov["dataset"]["sha256"]) == 64
    assert prov["dataset"]["sha256"] == prov["dataset_sha256"]
    assert prov["training_config"]["preset"] == "cpu" and prov["step"] > 0 and prov["training_commit"]
    ev = prov["closed_loop"]
    assert ev["kind"] == "parity" and ev["free_noise"]["served"]["episodes"] >= 100
    assert ev["free_noise"]["served"]["success_rate"] >= 0.8
    size = sum(p.stat().st_size for p in DEFAULT_BUNDLE_DIR.iterdir())
    assert size <= 40 * 2**20


def test_default_bundle_lifts_the_cube_over_zenoh(tmp_path, capsys):
    with RunningServer(DEFAULT_BUNDLE_DIR) as srv:
        rc = cli.main(["--server", srv.zenoh_endpoint, "--namespace", "test", "--episodes", "3",
                       "--seed-start", str(SEED_START), "--noise-stream", str(NOISE_STREAM),
                       "--out", str(tmp_path), "--no-progress"])
    s = json.loads((tmp_path / "summary.json").read_text())
    assert rc == 0 and s["model"]["trained"] is True and s["episodes"] == 3
    assert s["successes"] >= 2, s["per_seed"]
