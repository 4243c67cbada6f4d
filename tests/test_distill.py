"""focuspool-distill: a one-step student of a trained DDIM policy."""

import json

import pytest
import torch
from helpers.training import smoke_cfg

from training.checkpoint import load_policy
from training.data.synthetic import write_synthetic_file
from training.distill import DistillConfig, Distiller, main
from training.train import Trainer


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
    root = tmp_path_factory.mktemp("distill")
    data = root / "syn.hdf5"
    write_synthetic_file(str(data), n_demos=4, length=40)
    Trainer(smoke_cfg(data, root / "teacher", max_steps=3, **{"eval.every_epochs": 0})).fit()
    return root / "teacher" / "latest"


def _cfg(teacher, out, **kw):
    base = {"student_steps": 1, "crops": 2, "steps": 20, "batch_size": 16, "lr": 1e-3, "checkpoint_every": 10,
            "log_every": 1, "progress": False}
    return DistillConfig(teacher=str(teacher), out=str(out), **{**base, **kw})


@pytest.mark.slow
def test_the_student_learns_the_teachers_chunks_in_one_step_and_keeps_the_teachers_encoder(teacher, tmp_path):
    record = Distiller(_cfg(teacher, tmp_path / "s")).fit()
    # a barely trained teacher: its chunks, not a policy, are what the student fits here
    losses = [json.loads(x)["loss"] for x in (tmp_path / "s" / "distill.jsonl").read_text().splitlines()]
    assert len(losses) == 20 and sum(losses[-5:]) < 0.5 * sum(losses[:5])
    student, meta = load_policy(tmp_path / "s" / "best")
    assert (student.cfg.head.sampler, student.cfg.head.inference_steps, student.cfg.head.ddim_start) == ("ddim", 1, 80)
    assert meta["distilled"]["gap_after"] == record["gap_after"]
    assert student.net_timesteps() == [80.0]
    ref, _ = load_policy(teacher)
    t_state, s_state = ref.state_dict(), student.state_dict()
    for name, value in t_state.items():
        same = torch.equal(value, s_state[name])
        assert same != name.startswith("denoiser."), name  # only the UNet changed; some UNet weight did
    assert any(not torch.equal(t_state[n], s_state[n]) for n in t_state if n.startswith("denoiser."))


@pytest.mark.slow
def test_an_interrupted_distillation_resumes_where_it_stopped_and_refuses_another_config(teacher, tmp_path, capsys):
    out = tmp_path / "r"
    Distiller(_cfg(teacher, out, steps=4, checkpoint_every=2)).fit()
    capsys.readouterr()
    Distiller(_cfg(teacher, out, steps=6, checkpoint_every=2)).fit()
    assert "resumed" in (err := capsys.readouterr().err) and "at step 4" in err
    steps = [json.loads(x)["step"] for x in (out / "distill.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5, 6]
    with pytest.raises(ValueError, match="another distillation"):
        Distiller(_cfg(teacher, out, steps=8, start=60)).fit()


def test_bad_settings_are_refused_naming_the_setting_before_anything_is_read(tmp_path, capsys):
    teacher = tmp_path / "no-such-run" / "best"  # never opened: the settings are checked first
    assert main(["--teacher", str(teacher), "--out", str(tmp_path / "x"), "--student-steps", "5"]) == 2
    assert "student_steps must be at least 1 and fewer than teacher_steps (5)" in capsys.readouterr().err
    with pytest.raises(ValueError, match="crops must be at least 1"):
        _cfg(teacher, tmp_path, crops=0).check()
    assert main(["--teacher", str(teacher), "--out", str(tmp_path / "x")]) == 2
    assert "no-such-run" in capsys.readouterr().err  # a missing teacher is named
