import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from helpers.training import smoke_cfg
from safetensors.torch import load_file

from training.checkpoint import CheckpointError, load_policy, load_train_state, read_meta, save_checkpoint
from training.config import build_config, parse_override
from training.data.synthetic import write_synthetic_file
from training.plots import read_metrics
from training.train import Trainer, prior_weight
from training.train_cli import _build_cli_config, _parser

# starts simulators, servers, trainings or exports: left out of `pytest -m "not slow"`
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "syn.hdf5"
    write_synthetic_file(str(path), n_demos=4, length=40)
    return path


def test_the_crop_baseline_trains_its_heatmap_on_the_targets_throughout(demo_file, tmp_path, capsys):
    crop = build_config("paper", overrides=[parse_override("policy.encoder.pooling.method=rvt2_crop")])
    assert prior_weight(crop, 0) == prior_weight(crop, 10**6) == crop.prior.crop_heatmap_weight == 1.0
    trainer = Trainer(smoke_cfg(demo_file, tmp_path / "crop", **{"policy.encoder.pooling.method": "rvt2_crop",
                                                                  "max_steps": 3}))
    assert "attention prior: on: the crop baseline's heatmap trains on the targets" in capsys.readouterr().err
    trainer.fit()
    steps = [r for r in read_metrics(tmp_path / "crop/metrics.jsonl") if "loss" in r]
    assert steps and all(r["prior_weight"] == 1.0 and r["prior_loss"] > 0 for r in steps)


def test_the_crop_baseline_is_refused_when_one_view_has_no_target(demo_file, tmp_path):
    import shutil

    import h5py
    import numpy as np

    data = tmp_path / "one_view.hdf5"
    shutil.copy(demo_file, data)
    with h5py.File(data, "r+") as f:  # the wrist camera looks away: nothing projects into it
        for demo in f["data"].values():
            E = demo["camera/robot0_eye_in_hand/extrinsics"]
            E[...] = np.broadcast_to(np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -100.0], [0, 0, 0, 1]]), E.shape)
    crop = {"policy.encoder.pooling.method": "rvt2_crop"}
    with pytest.raises(ValueError, match=r"no frame of the training data has an attention target in "
                                         r"robot0_eye_in_hand \(attention targets, agentview: [1-9]"):
        Trainer(smoke_cfg(data, tmp_path / "crop", **crop))
    Trainer(smoke_cfg(data, tmp_path / "fp"))  # FocusPool trains on the view that has them


def test_a_file_without_masks_trains_on_all_its_demos_and_a_named_split_is_used(tmp_path, capsys):
    path = tmp_path / "nomask.hdf5"
    write_synthetic_file(str(path), n_demos=3, length=30, n_valid=1, masks=False)
    trainer = Trainer(smoke_cfg(path, tmp_path / "run"))
    assert trainer.dataset.names == ["demo_0", "demo_1", "demo_2"]
    assert "has no mask/ group: training on all its demos" in capsys.readouterr().err
    masked = tmp_path / "masked.hdf5"
    write_synthetic_file(str(masked), n_demos=3, length=30, n_valid=1)
    assert Trainer(smoke_cfg(masked, tmp_path / "valid", data_split="valid")).dataset.names == ["demo_2"]


def test_pretrained_weights_reach_every_resnet_of_the_policy_the_crop_trunks_too(demo_file, tmp_path):
    from model.resnet import ResNet18Trunk

    torch.manual_seed(5)
    source = ResNet18Trunk("l4", norm="batch").state_dict()  # torchvision's key layout
    torch.save(source, tmp_path / "resnet18.pth")
    cfg = smoke_cfg(demo_file, tmp_path / "crop", **{"policy.encoder.pooling.method": "rvt2_crop"})
    cfg.pretrained = str(tmp_path / "resnet18.pth")
    policy = Trainer(cfg).policy
    trunks = [m for m in policy.modules() if isinstance(m, ResNet18Trunk)]
    cams = len(cfg.policy.encoder.cameras)
    assert len(trunks) == 2 * cams  # a backbone and a crop trunk per view
    for trunk in trunks:
        assert torch.equal(trunk.conv1.weight, source["conv1.weight"])
        assert torch.equal(trunk.layer2[0].conv1.weight, source["layer2.0.conv1.weight"])


def test_a_stored_crop_run_from_before_the_target_crops_reads_as_it_trained():
    from training.config import normalised_train_config
    from training.train import policy_config_differences

    new = build_config("smoke", overrides=[parse_override("policy.encoder.pooling.method=rvt2_crop")])
    old = new.model_dump(mode="json")
    del old["policy"]["encoder"]["pooling"]["crop_target_jitter"]  # as written before the setting existed
    assert normalised_train_config(old)["policy"]["encoder"]["pooling"]["crop_target_jitter"] is None
    assert policy_config_differences(old["policy"], new.policy) == [
        "encoder.pooling.crop_target_jitter (None vs 0.1)"]  # a resume would change what it computes: refused
    # for every other method the setting means nothing: today's default, and such runs resume
    avg = build_config("smoke", overrides=[parse_override("policy.encoder.pooling.method=avgpool")])
    stored = avg.model_dump(mode="json")
    del stored["policy"]["encoder"]["pooling"]["crop_target_jitter"]
    assert policy_config_differences(stored["policy"], avg.policy) == []
    assert normalised_train_config(stored) == avg.model_dump(mode="json")


def test_a_preset_handed_out_and_changed_stays_as_it_was():
    from training.config import PRESETS, preset_dict

    before = json.dumps(PRESETS, sort_keys=True)
    d = preset_dict("smoke")
    d.setdefault("policy", {}).setdefault("encoder", {}).setdefault("pooling", {})["method"] = "rvt2_crop"
    d["policy"]["head"]["down_dims"].append(128)
    assert json.dumps(PRESETS, sort_keys=True) == before
    assert build_config("smoke").policy.encoder.pooling.method == "focuspool"
    assert preset_dict("smoke")["policy"]["head"]["down_dims"] == [16, 32, 64]


def test_prior_weight_schedule():
    cfg = build_config("paper")
    assert prior_weight(cfg, 0) == pytest.approx(2e-4)
    assert prior_weight(cfg, 2500) == pytest.approx(1e-4)
    assert prior_weight(cfg, 5000) == 0.0 and prior_weight(cfg, 9000) == 0.0
    avg = build_config("paper", overrides=[parse_override("policy.encoder.pooling.method=avgpool")])
    assert prior_weight(avg, 0) == 0.0
    afa = build_config("paper", overrides=[parse_override("policy.encoder.pooling.method=afa")])
    assert prior_weight(afa, 0) == 0.0
    afa_on = build_config(
        "paper",
        overrides=[parse_override("policy.encoder.pooling.method=afa"), parse_override("prior.apply_to_afa=true")],
    )
    assert prior_weight(afa_on, 0) == pytest.approx(2e-4)


def test_presets_match_the_reference_recipe():
    paper = build_config("paper")
    assert paper.policy.head.down_dims == (512, 1024, 2048)
    assert paper.batch_size == 128 and paper.epochs == 500
    assert paper.policy.head.sampler == "ddpm" and paper.policy.head.inference_steps == 100
    assert paper.optim.lr == 1e-4 and paper.optim.betas == (0.95, 0.999) and paper.optim.warmup_steps == 500
    assert paper.prior.weight == 2e-4 and paper.prior.decay_steps == 5000 and paper.prior.sigma == 1.3
    with pytest.raises(Exception, match="batch_size"):
        build_config("cpu", overrides=[{"batch_size": 0}])


def _params(policy):
    return {k: v.clone() for k, v in policy.state_dict().items()}


def test_resumed_run_matches_uninterrupted_run(demo_file, tmp_path):
    straight = Trainer(smoke_cfg(demo_file, tmp_path / "a"))
    straight.fit()
    interrupted = Trainer(smoke_cfg(demo_file, tmp_path / "b"))
    interrupted.fit(until_step=3)
    assert read_meta(tmp_path / "b" / "latest")["step"] == 3
    resumed = Trainer(smoke_cfg(demo_file, tmp_path / "b"), resume=True)
    assert resumed.step == 3
    resumed.fit()
    a, b = _params(straight.policy), _params(resumed.policy)
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-6), k
    ea, eb = (
        load_file(str(tmp_path / "a/latest/policy.safetensors")),
        load_file(str(tmp_path / "b/latest/policy.safetensors")),
    )
    for k in ea:
        assert torch.allclose(ea[k], eb[k], atol=1e-6), k
    # The run changed the weights, so the equality above is not trivial.
    fresh = Trainer(smoke_cfg(demo_file, tmp_path / "c"))
    assert any(not torch.allclose(a[k], v) for k, v in fresh.policy.state_dict().items() if v.is_floating_point())
    records = [json.loads(x) for x in (tmp_path / "a/metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if "loss" in r] == [1, 2, 3, 4, 5, 6]
    assert all(0 <= r["data_wait_frac"] <= 1 and r["samples_per_s"] > 0 for r in records if "loss" in r)
    assert (tmp_path / "a/plots/loss.png").stat().st_size > 1000


def test_metrics_history_drops_steps_superseded_by_a_resume(tmp_path):
    # A run checkpointed at step 2, logged steps 3 and 4, was killed and resumed from step 2.
    lines = [{"step": s, "loss": 1.0} for s in (1, 2, 3, 4)] + [{"event": "eval", "step": 4, "success_rate": 0.5}]
    lines += [{"event": "resumed", "step": 2}] + [{"step": s, "loss": 0.5} for s in (3, 4, 5)]
    log = tmp_path / "metrics.jsonl"
    log.write_text("".join(json.dumps(x) + "\n" for x in lines))
    history = read_metrics(log)
    assert [(r["step"], r["loss"]) for r in history if "loss" in r] == [
        (1, 1.0),
        (2, 1.0),
        (3, 0.5),
        (4, 0.5),
        (5, 0.5),
    ]
    assert not [r for r in history if r.get("event") == "eval"]


def test_corrupt_or_truncated_checkpoint_is_refused(demo_file, tmp_path):
    Trainer(smoke_cfg(demo_file, tmp_path / "r", max_steps=1)).fit()
    ckpt = tmp_path / "r" / "latest"
    policy, meta = load_policy(ckpt)
    assert meta["step"] == 1
    weights = ckpt / "policy.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="policy.safetensors"):
        load_policy(ckpt)
    with pytest.raises(CheckpointError, match="corrupt"):
        Trainer(smoke_cfg(demo_file, tmp_path / "r", max_steps=1), resume=True)
    (ckpt / "meta.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="meta.json"):
        load_policy(ckpt)


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_ddp_two_gloo_processes_run_two_steps(demo_file, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", str(_free_port()),
        "-m", "training.train_cli", "--preset", "smoke", "--data", str(demo_file), "--out", str(out),
        "--set", "max_steps=2", "--batch-size", "4", "--pooling", "rcp",
    ]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    steps = [json.loads(x)["step"] for x in (out / "metrics.jsonl").read_text().splitlines() if '"loss"' in x]
    assert steps == [1, 2]
    assert read_meta(out / "latest")["step"] == 2
    # RcP's negative queue holds both ranks' positives: per camera, 2 steps x 4 windows x 2 observation
    # frames x 2 ranks (rank 0's alone, as DDP's buffer broadcast left it before, would be 16)
    model = load_train_state(out / "latest")["model"]
    pointers = {k: int(v) for k, v in model.items() if k.endswith("queue_ptr")}
    assert pointers and set(pointers.values()) == {32}, pointers


def test_cli_reports_bad_config_naming_the_field(demo_file, tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "training.train_cli", "--preset", "smoke", "--data", str(demo_file),
         "--out", str(tmp_path / "x"), "--set", "optim.lr=-1"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert "optim.lr" in proc.stderr and "greater than 0" in proc.stderr


def _cli_config(*argv):
    return _build_cli_config(_parser().parse_args(list(argv)))


def test_cli_config_resolution(tmp_path):
    # --head diffusion on the paper preset keeps its DDPM sampler; switching kind picks a sampler of that kind.
    assert _cli_config("--preset", "paper", "--head", "diffusion").policy.head.sampler == "ddpm"
    assert _cli_config("--preset", "paper", "--head", "flow").policy.head.sampler == "flow"
    # No --preset: cpu, unless the --config file names one; a conflict is refused.
    assert _cli_config().preset == "cpu"
    file = tmp_path / "c.yaml"
    file.write_text("preset: paper\nbatch_size: 32\n")
    cfg = _cli_config("--config", str(file))
    assert cfg.preset == "paper" and cfg.batch_size == 32 and cfg.policy.head.down_dims == (512, 1024, 2048)
    with pytest.raises(ValueError, match="conflicts"):
        _cli_config("--config", str(file), "--preset", "cpu")
    with pytest.raises(ValueError, match="key.path=value"):
        _cli_config("--set", "epochs")
    # a delta frame set for absolute targets would be silently ignored: refused, naming the field
    assert _cli_config("--set", "action_mode=delta", "--set", "delta_frame=base").delta_frame == "base"
    with pytest.raises(ValueError, match="delta_frame.*action_mode='delta' only"):
        _cli_config("--set", "delta_frame=world")
    assert _cli_config("--init-from", "runs/a/best").init_from == "runs/a/best"


def test_environment_variables_sit_between_the_config_file_and_the_flags(tmp_path, monkeypatch):
    file = tmp_path / "c.yaml"
    file.write_text("batch_size: 32\noptim:\n  lr: 5.0e-4\n")
    monkeypatch.setenv("FOCUSPOOL_TRAIN_BATCH_SIZE", "16")  # beats the file
    monkeypatch.setenv("FOCUSPOOL_TRAIN_OPTIM__WEIGHT_DECAY", "0.01")  # nested, beats the preset
    monkeypatch.setenv("FOCUSPOOL_TRAIN_POLICY__HEAD__DOWN_DIMS", "[8, 16, 32]")
    cfg = _cli_config("--preset", "smoke", "--config", str(file))
    assert cfg.batch_size == 16 and cfg.optim.lr == 5e-4 and cfg.optim.weight_decay == 0.01
    assert cfg.policy.head.down_dims == (8, 16, 32) and cfg.epochs == 1  # the smoke preset underneath
    assert _cli_config("--preset", "smoke", "--batch-size", "4").batch_size == 4  # flags beat the environment
    assert _cli_config("--preset", "smoke", "--set", "batch_size=2").batch_size == 2
    monkeypatch.setenv("FOCUSPOOL_TRAIN_OPTIM__LR", "-1")
    with pytest.raises(ValueError, match=r"optim\.lr: Input should be greater than 0 \(got '-1'\)"):
        _cli_config("--preset", "smoke")
    monkeypatch.delenv("FOCUSPOOL_TRAIN_OPTIM__LR")
    monkeypatch.setenv("FOCUSPOOL_TRAIN_OPTIM__LEARNING_RATE", "1e-3")  # a typo is refused, not ignored
    with pytest.raises(ValueError, match="FOCUSPOOL_TRAIN_OPTIM__LEARNING_RATE names no training setting"):
        _cli_config("--preset", "smoke")
    monkeypatch.delenv("FOCUSPOOL_TRAIN_OPTIM__LEARNING_RATE")
    # a config rebuilt from a checkpoint never reads the environment
    from training.config import config_from_dict

    assert config_from_dict(cfg.model_dump(mode="json")).batch_size == 16
    monkeypatch.setenv("FOCUSPOOL_TRAIN_BATCH_SIZE", "64")
    assert config_from_dict(cfg.model_dump(mode="json")).batch_size == 16


def test_print_config_shows_the_complete_resolved_config(tmp_path):
    out = subprocess.run([sys.executable, "-m", "training.train", "--preset", "cpu", "--print-config",
                          "--set", "epochs=7"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    cfg = json.loads(out.stdout)
    assert cfg["preset"] == "cpu" and cfg["epochs"] == 7 and cfg["policy"]["head"]["down_dims"] == [32, 64, 128]
    assert set(cfg) >= {"data", "out", "policy", "optim", "prior", "eval", "ema"}  # every field, not a diff


def test_fresh_run_refuses_an_occupied_run_directory(demo_file, tmp_path):
    Trainer(smoke_cfg(demo_file, tmp_path / "o", max_steps=2)).fit()
    with pytest.raises(FileExistsError, match="--overwrite"):
        Trainer(smoke_cfg(demo_file, tmp_path / "o", max_steps=2))
    Trainer(smoke_cfg(demo_file, tmp_path / "o", max_steps=1), overwrite=True).fit()
    steps = [r["step"] for r in read_metrics(tmp_path / "o/metrics.jsonl") if "loss" in r]
    assert steps == [1] and read_meta(tmp_path / "o/latest")["step"] == 1
    # two fresh trainings of one directory, both claiming it while it was empty: the one that
    # reaches fit second finds the other's finished run and refuses, instead of mixing into it
    late = Trainer(smoke_cfg(demo_file, tmp_path / "race", max_steps=1))
    Trainer(smoke_cfg(demo_file, tmp_path / "race", max_steps=1)).fit()
    with pytest.raises(FileExistsError, match="already holds a run"):
        late.fit()
    assert [r["step"] for r in read_metrics(tmp_path / "race/metrics.jsonl") if "loss" in r] == [1]


def test_resume_refuses_a_different_seed_or_data_set(demo_file, tmp_path):
    Trainer(smoke_cfg(demo_file, tmp_path / "s", max_steps=2)).fit()
    with pytest.raises(ValueError, match="seed=0"):
        Trainer(smoke_cfg(demo_file, tmp_path / "s", seed=1), resume=True)
    other = tmp_path / "other.hdf5"
    write_synthetic_file(str(other), n_demos=4, length=41)
    with pytest.raises(ValueError, match="not the data set"):
        Trainer(smoke_cfg(other, tmp_path / "s"), resume=True)
    with pytest.raises(ValueError, match="data_split=train, this run has all"):  # other windows, other stats
        Trainer(smoke_cfg(demo_file, tmp_path / "s", data_split="all"), resume=True)


def test_a_resume_applies_changed_optimiser_settings(demo_file, tmp_path):
    # restoring the optimiser's state puts back the saved lr, betas and weight decay; the
    # settings the resume reports as changed must be the ones it trains with
    Trainer(smoke_cfg(demo_file, tmp_path / "o", max_steps=2)).fit()
    same = Trainer(smoke_cfg(demo_file, tmp_path / "o", max_steps=2), resume=True)
    saved = load_train_state(tmp_path / "o" / "latest")["optimizer"]["param_groups"][0]
    assert same.optimizer.param_groups[0]["lr"] == saved["lr"]  # unchanged settings: the very same values
    changed = Trainer(smoke_cfg(demo_file, tmp_path / "o", max_steps=2, **{"optim.lr": 3e-5,
                                                                           "optim.weight_decay": 0.1}), resume=True)
    group, lam = changed.optimizer.param_groups[0], changed.scheduler.lr_lambdas[0]
    assert group["weight_decay"] == 0.1 and changed.scheduler.base_lrs == [3e-5]
    assert group["lr"] == pytest.approx(3e-5 * lam(changed.scheduler.last_epoch))
    assert group["lr"] != pytest.approx(saved["lr"])


def test_a_checkpoint_moved_aside_by_a_dead_save_is_recovered(tmp_path):
    from model.policy import FocusPoolPolicy

    ckpt = save_checkpoint(tmp_path / "latest", FocusPoolPolicy(build_config("smoke").policy), {"step": 4})
    # The writer died after moving `latest` aside and before renaming the new one in;
    # an earlier death left a half-built temporary directory.
    ckpt.rename(tmp_path / ".latest.old-999-abcd")
    (tmp_path / ".latest.tmp-998-ef01").mkdir()
    # Readers fall back to the aside copy without renaming it.
    assert read_meta(tmp_path / "latest")["step"] == 4
    assert load_policy(tmp_path / "latest")[1]["step"] == 4
    assert (tmp_path / ".latest.old-999-abcd").is_dir() and not (tmp_path / "latest").exists()
    # The next save (the writer) puts it back first, then replaces it and sweeps the leftovers.
    save_checkpoint(tmp_path / "latest", load_policy(tmp_path / "latest")[0], {"step": 5})
    assert read_meta(tmp_path / "latest")["step"] == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest"]


def test_a_failing_evaluation_is_logged_and_training_goes_on(demo_file, tmp_path):
    cfg = smoke_cfg(demo_file, tmp_path / "e", max_steps=4, **{"eval.every_epochs": 1, "eval.task": "no_such_task",
                                                                "eval.episodes": 1})
    result = Trainer(cfg).fit()
    assert result["step"] == 4
    events = [r for r in read_metrics(tmp_path / "e/metrics.jsonl") if r.get("event") == "eval_failed"]
    assert events and "no_such_task" in events[0]["error"]
    assert read_meta(tmp_path / "e/latest")["step"] == 4


def test_sigterm_saves_latest_and_the_run_resumes_from_its_own_config(demo_file, tmp_path):
    out = tmp_path / "t"
    cmd = [sys.executable, "-m", "training.train", "--preset", "smoke", "--data", str(demo_file), "--out", str(out),
           "--set", "max_steps=400", "--set", "checkpoint_every_steps=1000", "--set", "epochs=100"]
    proc = subprocess.Popen(cmd, cwd=REPO, env={**os.environ, "OMP_NUM_THREADS": "1"},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        log = out / "metrics.jsonl"
        deadline = time.time() + 240
        while not (log.exists() and log.read_text().count('"loss"') >= 3):
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            assert time.time() < deadline, "the run logged no steps in 240 s"
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, err[-2000:]
    stopped = read_meta(out / "latest")["step"]
    assert 3 <= stopped < 400  # saved at the signal, not at a checkpoint interval (every 1000)
    assert "continue with --resume" in err
    # --resume with only --out takes the run's own config (smoke, max_steps=400) from the checkpoint.
    resumed = Trainer(_cli_config("--out", str(out), "--resume", "--set", f"max_steps={stopped + 2}"), resume=True)
    assert resumed.step == stopped and resumed.cfg.preset == "smoke" and resumed.cfg.epochs == 100
    resumed.fit()
    assert read_meta(out / "latest")["step"] == stopped + 2


_WINDOWS: dict[str, int] = {}


@pytest.fixture(scope="module")
def small_demo_file(tmp_path_factory):
    """Fewer windows than ``demo_file``: the evaluation tests train on all of them in every
    step (one batch an epoch), a dozen times."""
    path = tmp_path_factory.mktemp("small") / "syn.hdf5"
    write_synthetic_file(str(path), n_demos=3, length=20)
    return path


def _one_batch_per_epoch(demo_file, out, **extra):
    """Epoch == step, with a 2-step simulator evaluation after every one."""
    if str(demo_file) not in _WINDOWS:  # a probe trainer per file, not per run
        _WINDOWS[str(demo_file)] = len(Trainer(smoke_cfg(demo_file, out / "probe")).dataset)
    windows = _WINDOWS[str(demo_file)]
    return smoke_cfg(demo_file, out, batch_size=windows, epochs=3, **{"eval.every_epochs": 1, "eval.episodes": 1,
                                                                      "eval.max_steps": 2, **extra})


def test_a_stop_at_an_evaluation_epoch_evaluates_on_resume_and_the_curve_is_unchanged(small_demo_file, tmp_path,
                                                                                       monkeypatch):
    straight = Trainer(_one_batch_per_epoch(small_demo_file, tmp_path / "a", max_steps=3))
    straight.fit()
    # Step 1 is also a checkpoint step: the stop must rewrite `latest` with the evaluation pending.
    stopped = Trainer(_one_batch_per_epoch(small_demo_file, tmp_path / "b", max_steps=3, checkpoint_every_steps=1))
    stopped._signal = signal.SIGTERM  # as if the handler had run during step 1
    assert stopped.fit()["interrupted"] and read_meta(tmp_path / "b/latest")["step"] == 1
    assert not [r for r in read_metrics(tmp_path / "b/metrics.jsonl") if r.get("event") == "eval"]
    resumed = Trainer(
        _one_batch_per_epoch(small_demo_file, tmp_path / "b", max_steps=3, checkpoint_every_steps=1), resume=True
    )
    resumed.fit()
    evals = [r["step"] for r in read_metrics(tmp_path / "b/metrics.jsonl") if r.get("event") == "eval"]
    assert evals == [1, 2, 3]  # the evaluation the stop skipped ran first
    # A stop that arrives during that pending evaluation: once it has run, `latest` no
    # longer says pending, and the next resume does not run it again.
    d = tmp_path / "d"
    first = Trainer(_one_batch_per_epoch(small_demo_file, d, max_steps=3, checkpoint_every_steps=1))
    first._signal = signal.SIGTERM
    first.fit()
    real = Trainer._evaluate

    def stopped_during(self, epochs_done):
        real(self, epochs_done)
        self._signal = signal.SIGTERM

    monkeypatch.setattr(Trainer, "_evaluate", stopped_during)
    assert Trainer(_one_batch_per_epoch(small_demo_file, d, max_steps=3, checkpoint_every_steps=1),
                   resume=True).fit()["interrupted"]
    monkeypatch.undo()
    assert load_train_state(d / "latest")["pending_eval"] == -1
    assert [r["step"] for r in read_metrics(d / "metrics.jsonl") if r.get("event") == "eval"] == [1]
    again = Trainer(_one_batch_per_epoch(small_demo_file, d, max_steps=3, checkpoint_every_steps=1), resume=True)
    assert again._pending_eval == -1  # nothing to run again first
    # A run that ended right after an evaluation (its `latest` saved just before it) and
    # resumed: the evaluation drew sampling noise, which must not have moved the training RNG.
    after_eval = Trainer(_one_batch_per_epoch(small_demo_file, tmp_path / "c", max_steps=3))
    after_eval.fit(until_step=1)
    assert [r["step"] for r in read_metrics(tmp_path / "c/metrics.jsonl") if r.get("event") == "eval"] == [1]
    after_eval = Trainer(_one_batch_per_epoch(small_demo_file, tmp_path / "c", max_steps=3), resume=True)
    after_eval.fit()
    a = _params(straight.policy)
    for other in (resumed, after_eval):
        b = _params(other.policy)
        for k in a:
            assert torch.allclose(a[k], b[k], atol=1e-6), k


class _Killed(BaseException):
    """What the process sees of a SIGKILL: nothing runs after it (no handler, no finally that saves)."""


def test_a_kill_during_an_evaluation_evaluates_that_checkpoint_on_resume(small_demo_file, tmp_path, monkeypatch):
    from training.checkpoint import load_train_state
    from training.train import PENDING_EVAL_FILE

    cfg = _one_batch_per_epoch(small_demo_file, tmp_path / "run", max_steps=1)
    real = Trainer._evaluate

    def killed(self, epochs_done):
        raise _Killed

    monkeypatch.setattr(Trainer, "_evaluate", killed)
    with pytest.raises(_Killed):
        Trainer(cfg).fit()
    latest, marker = tmp_path / "run" / "latest", tmp_path / "run" / PENDING_EVAL_FILE
    assert read_meta(latest)["step"] == 1 and load_train_state(latest)["pending_eval"] == -1
    assert json.loads(marker.read_text()) == {"step": 1, "epoch": 1}
    monkeypatch.setattr(Trainer, "_evaluate", real)
    Trainer(cfg, resume=True).fit()
    evals = [r["step"] for r in read_metrics(tmp_path / "run/metrics.jsonl") if r.get("event") == "eval"]
    assert evals == [1] and not marker.exists()  # the killed one, once
    Trainer(cfg, resume=True).fit()  # and a resume from the end repeats nothing
    assert [r["step"] for r in read_metrics(tmp_path / "run/metrics.jsonl") if r.get("event") == "eval"] == [1]


def test_a_second_training_of_the_same_directory_is_refused_naming_the_holder(demo_file, tmp_path):
    from training.train import LOCK_FILE, RunDirectoryBusy

    out = tmp_path / "run"
    Trainer(smoke_cfg(demo_file, out, max_steps=1)).fit()
    resumed = Trainer(smoke_cfg(demo_file, out, max_steps=2), resume=True)  # built before the other holds it
    holder = subprocess.Popen(
        [sys.executable, "-c", "import fcntl, os, sys\n"
         f"f = open({str(out / LOCK_FILE)!r}, 'a+'); fcntl.lockf(f, fcntl.LOCK_EX)\n"
         "f.seek(0); f.truncate(); f.write(f'{os.getpid()}\\n'); f.flush(); print('held', flush=True)\n"
         "sys.stdin.read()"],  # holds it until killed
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RunDirectoryBusy, match=f"pid {holder.pid}"):
            resumed.fit()
        with pytest.raises(RunDirectoryBusy):
            Trainer(smoke_cfg(demo_file, out, max_steps=2), resume=True)
        with pytest.raises(RunDirectoryBusy):  # --overwrite must not delete what the holder writes
            Trainer(smoke_cfg(demo_file, out, max_steps=1), overwrite=True)
        assert read_meta(out / "latest")["step"] == 1
    finally:
        holder.kill()
        holder.wait()
    resumed.fit()  # a dead holder holds nothing
    assert read_meta(out / "latest")["step"] == 2


def test_resume_names_changed_settings_at_any_depth_and_not_settings_added_since(demo_file, tmp_path, capsys):
    out = tmp_path / "run"
    Trainer(smoke_cfg(demo_file, out, max_steps=1)).fit()
    meta_file = out / "latest" / "meta.json"
    meta = json.loads(meta_file.read_text())
    del meta["train_config"]["prior"]["crop_heatmap_weight"]  # as a version without the setting wrote it
    meta_file.write_text(json.dumps(meta))
    capsys.readouterr()
    Trainer(smoke_cfg(demo_file, out, max_steps=2), resume=True)
    assert "changed settings: max_steps (1 vs 2)" in capsys.readouterr().err
    Trainer(smoke_cfg(demo_file, out, max_steps=1, **{"optim.lr": 0.5}), resume=True)
    err = capsys.readouterr().err
    assert "changed settings: optim.lr (" in err and "prior" not in err.split("changed settings:")[1]


def test_a_checkpoint_from_before_a_setting_existed_resumes_and_a_real_difference_is_named():
    from model.config import PolicyConfig
    from training.train import policy_config_differences

    current = PolicyConfig()
    saved = current.model_dump(mode="json")
    del saved["encoder"]["pooling"]["crop_zoom"]  # written by a version without this setting
    assert policy_config_differences(saved, current) == []
    saved["encoder"]["stage"] = "l3"
    saved["encoder"]["pooling"]["crop_zoom"] = 2.0
    changed = policy_config_differences(saved, current)
    assert len(changed) == 2 and changed[0].startswith("encoder.pooling.crop_zoom")
    assert changed[1].startswith("encoder.stage ('l3'")


def test_bfloat16_on_the_cpu_trains_under_autocast_keeps_float32_weights_and_resume_holds_it(
        demo_file, tmp_path, capsys):
    runs = {}
    for precision in ("float32", "bfloat16"):
        trainer = Trainer(smoke_cfg(demo_file, tmp_path / precision, max_steps=2, precision=precision))
        trainer.fit()
        runs[precision] = _params(trainer.policy)
        assert all(p.dtype == torch.float32 for p in trainer.policy.parameters())
    err = capsys.readouterr().err
    assert "arithmetic: float32 on cpu" in err and "arithmetic: bfloat16 autocast on cpu" in err
    # same seed, same data: only the arithmetic differs, and it shows in the weights
    assert any(not torch.equal(runs["float32"][k], runs["bfloat16"][k]) for k in runs["float32"])
    with pytest.raises(ValueError, match="precision=bfloat16"):
        Trainer(smoke_cfg(demo_file, tmp_path / "bfloat16", precision="auto"), resume=True)
    Trainer(smoke_cfg(demo_file, tmp_path / "bfloat16", precision="bfloat16", max_steps=3), resume=True).fit()
    assert read_meta(tmp_path / "bfloat16/latest")["step"] == 3
    # "auto" on CUDA is bfloat16: a checkpoint written there does not resume as "auto" on the CPU
    meta_file = tmp_path / "float32/latest/meta.json"
    meta = json.loads(meta_file.read_text())
    meta["train_config"].update(precision="auto", device="cuda")
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"precision=auto on cuda \(bfloat16 autocast\)"):
        Trainer(smoke_cfg(demo_file, tmp_path / "float32", precision="auto"), resume=True)


@pytest.mark.parametrize("what", ["loss", "gradient"])
def test_a_non_finite_loss_or_gradient_stops_training_and_writes_no_checkpoint(demo_file, tmp_path, what):
    """Before, a NaN trained on: the loss was NaN from there on and the run still exited 0,
    writing best/ and latest/. Now it stops with latest/ at the last finite checkpoint."""
    from training.train import NonFiniteLoss

    out = tmp_path / "nan"
    trainer = Trainer(smoke_cfg(demo_file, out, max_steps=8))  # smoke: a checkpoint every 3 steps
    forward = trainer.model.forward

    def poisoned(batch, **kwargs):
        losses = forward(batch, **kwargs)
        if trainer.step >= 4:
            if what == "loss":
                losses["loss"] = losses["loss"] * float("nan")
            else:  # a finite loss whose backward pass gives a NaN
                next(trainer.model.parameters()).register_hook(lambda g: g * float("nan"))
        return losses

    trainer.model.forward = poisoned
    with pytest.raises(NonFiniteLoss, match=f"training stopped at step 4: the {what} is not finite"):
        trainer.fit()
    assert read_meta(out / "latest")["step"] == 3 and not (out / "best").exists()
    events = [r for r in read_metrics(out / "metrics.jsonl") if r.get("event") == "non_finite"]
    assert [(e["what"], e["step"]) for e in events] == [(what, 4)]
    # the saved weights are the finite ones
    policy, _ = load_policy(out / "latest")
    assert all(torch.isfinite(p).all() for p in policy.parameters())


def test_a_fine_tuned_run_starts_from_the_checkpoints_weights_with_its_own_normaliser(demo_file, tmp_path):
    Trainer(smoke_cfg(demo_file, tmp_path / "a", max_steps=2)).fit()
    source = load_file(str(tmp_path / "a" / "best" / "policy.safetensors"))
    more = tmp_path / "more.hdf5"  # another recording: other windows, other stats
    write_synthetic_file(str(more), n_demos=6, length=43)
    tuned = Trainer(smoke_cfg(more, tmp_path / "b", max_steps=2, init_from=str(tmp_path / "a" / "best")))
    start = tuned.policy.state_dict()
    for key, value in source.items():
        if key.split(".")[0] in ("state_normalizer", "action_normalizer"):
            assert not torch.equal(start[key], value), key  # fitted to this run's data, not carried over
        else:
            assert torch.equal(start[key], value), key
    ema = tuned.ema.model.state_dict()
    assert all(torch.equal(ema[k], start[k]) for k in start)  # the EMA starts where the model does
    assert tuned.step == 0 and tuned.scheduler.last_epoch == 0  # a fresh schedule, not the source's
    tuned.fit()
    assert read_meta(tmp_path / "b" / "latest")["init_from"]["step"] == read_meta(tmp_path / "a" / "best")["step"]
    # the run resumes without reloading the source, and keeps the record of where it began
    (tmp_path / "a" / "best" / "policy.safetensors").unlink()
    resumed = Trainer(smoke_cfg(more, tmp_path / "b", max_steps=3, init_from=str(tmp_path / "a" / "best")),
                      resume=True)
    assert resumed.init_source["checkpoint"] == str(tmp_path / "a" / "best")


def test_fine_tuning_refuses_a_checkpoint_of_another_policy(demo_file, tmp_path):
    Trainer(smoke_cfg(demo_file, tmp_path / "a", max_steps=1)).fit()
    src = str(tmp_path / "a" / "best")
    with pytest.raises(ValueError, match="policy config differs .*kernel_size"):
        Trainer(smoke_cfg(demo_file, tmp_path / "b", init_from=src, **{"policy.head.kernel_size": 3}))
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        Trainer(smoke_cfg(demo_file, tmp_path / "d", init_from=str(tmp_path)))
