import math

import pytest
import torch
from pydantic import ValidationError

from model.config import HeadConfig, PolicyConfig
from model.normalizer import Normalizer
from model.policy import FocusPoolPolicy
from model.samplers import DiffusionSampler, FlowMatchingSampler, squaredcos_cap_v2_betas
from model.unet import ConditionalUnet1D


def _clean_target(b=3):
    return torch.rand(b, 16, 10, generator=torch.Generator().manual_seed(0)) * 1.8 - 0.9


def _noise_oracle(sampler, x0):
    abar = sampler.alphas_cumprod

    def net(x, t, cond):
        a = float(abar[int(t.reshape(-1)[0].item())])
        return (x - math.sqrt(a) * x0) / math.sqrt(1 - a)

    return net


@pytest.mark.parametrize("method,steps,start", [("ddim", 10, None), ("ddim", 1, None), ("ddpm", 100, None),
                                               ("ddim", 2, 80), ("ddim", 1, 80)])
def test_diffusion_with_perfect_noise_oracle_recovers_clean_actions(method, steps, start):
    sampler = DiffusionSampler(100)
    x0 = _clean_target()
    out = sampler.sample(_noise_oracle(sampler, x0), None, torch.randn_like(x0), method, steps, start=start)
    assert torch.allclose(out, x0, atol=1e-4)


def test_ddim_steps_spaced_below_a_start():
    s = DiffusionSampler(100)
    assert s.ddim_timesteps(5) == [80, 60, 40, 20, 0]  # the leading default, unchanged
    assert s.ddim_timesteps(2, start=80) == [80, 40]
    assert s.ddim_timesteps(1, start=80) == [80]
    assert s.ddim_timesteps(3, start=80) == [80, 53, 27]
    assert s.net_timesteps("ddim", 2, 90) == [90.0, 45.0]
    for steps, start in ((2, 100), (3, 2), (2, 0)):
        with pytest.raises(ValueError, match="ddim_start must be in"):
            s.ddim_timesteps(steps, start=start)


def test_a_policy_samples_with_its_ddim_start_and_keeps_it_when_steps_change():
    policy = _small_policy("diffusion", "ddim")
    obs, noise = _obs(), torch.randn(2, 16, 10)
    policy.use_sampler("ddim", 2)
    leading, _ = policy.predict_action(obs, noise)
    policy.use_sampler("ddim", 2, ddim_start=80)
    assert policy.cfg.head.ddim_start == 80 and policy.net_timesteps() == [80.0, 40.0]
    started, _ = policy.predict_action(obs, noise)
    assert not torch.equal(leading, started)
    policy.use_sampler(steps=1)
    assert policy.net_timesteps() == [80.0]
    policy.use_sampler("ddim", 5, ddim_start=None)
    assert policy.net_timesteps() == [80.0, 60.0, 40.0, 20.0, 0.0]
    with pytest.raises(ValidationError, match="ddim_start is a DDIM setting"):
        HeadConfig(kind="flow", sampler="flow", ddim_start=80)


def test_cosine_schedule_properties():
    betas = squaredcos_cap_v2_betas(100)
    assert betas.shape == (100,) and (betas > 0).all() and (betas <= 0.999).all()
    assert (betas[1:] >= betas[:-1]).all()  # noise grows with t
    abar = torch.cumprod(1 - betas, 0)
    assert abar[0] > 0.99 and abar[-1] < 1e-3
    assert DiffusionSampler(100).ddim_timesteps(10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]


def test_flow_matching_with_exact_velocity_recovers_target():
    sampler = FlowMatchingSampler()
    x1 = _clean_target()

    def velocity(x, s, cond):
        return (x1 - x) / (1 - s.reshape(-1)[0] / sampler.time_scale)

    out = sampler.sample(velocity, None, torch.randn_like(x1), steps=7)
    assert torch.allclose(out, x1, atol=1e-5)


def test_training_losses_have_zero_minimum_at_the_oracle():
    # each sample draws its own timestep: the oracles invert the noising per sample, so a
    # wrong target (noise vs x0, velocity sign) or a timestep off by one shows as a loss > 0
    sampler = DiffusionSampler(100)
    x0 = _clean_target(64)
    abar = sampler.alphas_cumprod.to(x0.dtype)

    def noise_oracle(x, t, cond):
        a = abar[t.long()].view(-1, 1, 1)
        return (x - a.sqrt() * x0) / (1 - a).sqrt()

    torch.manual_seed(1)
    assert sampler.training_loss(noise_oracle, x0, None) < 1e-8
    bad = sampler.training_loss(lambda x, t, c: torch.zeros_like(x), x0, None)
    assert bad > 0.5  # predicting zero noise costs about E[eps^2] = 1

    flow = FlowMatchingSampler()

    def velocity_oracle(x, t, cond):  # x = (1 - s) noise + s x0, so x0 - noise = (x0 - x) / (1 - s)
        s = (t / flow.time_scale).view(-1, 1, 1)
        return (x0 - x) / (1 - s)

    assert flow.training_loss(velocity_oracle, x0, None) < 1e-6
    assert flow.training_loss(lambda x, t, c: torch.zeros_like(x), x0, None) > 0.5


def test_unet_shapes_and_conditioning():
    net = ConditionalUnet1D(10, 64, down_dims=(32, 64, 128), kernel_size=5, n_groups=8)
    x = torch.randn(2, 16, 10)
    a = net(x, torch.tensor([5.0]), torch.zeros(2, 64))
    b = net(x, torch.tensor([5.0]), torch.ones(2, 64))
    c = net(x, torch.tensor([50.0]), torch.zeros(2, 64))
    assert a.shape == x.shape
    assert (a - b).abs().max() > 1e-6 and (a - c).abs().max() > 1e-6


def test_normalizer_maps_range_and_round_trips():
    norm = Normalizer(4)
    low, high = [0.0, -2.0, 5.0, 3.0], [1.0, 2.0, 5.0, 4.0]
    norm.fit(low, high, identity=[False, False, False, True])
    x = torch.tensor([low, high])
    y = norm.normalize(x)
    assert torch.allclose(y[:, :2], torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))
    assert torch.allclose(y[:, 2], torch.zeros(2))  # constant dimension -> 0, no division by zero
    assert torch.allclose(y[:, 3], x[:, 3])  # identity dimension
    assert torch.allclose(norm.unnormalize(y), x)
    with pytest.raises(ValueError):
        norm.fit([0.0], [1.0])


def _small_policy(kind="diffusion", sampler="ddim"):
    cfg = PolicyConfig(head=HeadConfig(kind=kind, sampler=sampler, down_dims=(32, 64, 128), inference_steps=4))
    policy = FocusPoolPolicy(cfg)
    policy.set_normalizer(
        {
            "state": {"min": [-1.0] * 10, "max": [1.0] * 10, "identity": [False] * 3 + [True] * 6 + [False]},
            "action": {"min": [-0.5] * 10, "max": [0.5] * 10, "identity": [False] * 3 + [True] * 6 + [False]},
        }
    )
    return policy.eval()


def _obs(b=2):
    g = torch.Generator().manual_seed(7)
    cams = ("agentview", "robot0_eye_in_hand")
    return {
        "images": {c: torch.rand(b, 2, 3, 76, 76, generator=g) for c in cams},
        "state": torch.rand(b, 2, 10, generator=g) * 2 - 1,
    }


@pytest.mark.parametrize("kind,sampler", [("diffusion", "ddim"), ("flow", "flow")])
def test_predict_action_is_deterministic_for_fixed_noise(kind, sampler):
    policy = _small_policy(kind, sampler)
    obs = _obs()
    noise = torch.randn(2, 16, 10)
    a1, attn1 = policy.predict_action(obs, noise)
    a2, attn2 = policy.predict_action(obs, noise.clone())
    assert a1.shape == (2, 16, 10)
    assert torch.equal(a1, a2)
    assert all(torch.equal(attn1[c], attn2[c]) for c in attn1)
    a3, _ = policy.predict_action(obs, torch.randn(2, 16, 10))
    assert not torch.equal(a1, a3)


def test_compute_loss_parts_and_prior_weight():
    policy = _small_policy().train()
    obs = _obs()
    cams = list(obs["images"])
    target = {c: torch.zeros(2, 2, 10, 10) for c in cams}
    for c in cams:
        target[c][..., 4, 4] = 1.0
    batch = {
        "obs": obs,
        "action": torch.rand(2, 16, 10) - 0.5,
        "attn_target": target,
        "attn_valid": {c: torch.tensor([[1.0, 1.0], [0.0, 0.0]]) for c in cams},
    }
    torch.manual_seed(0)
    out0 = policy.compute_loss(batch, prior_weight=0.0)
    torch.manual_seed(0)
    out1 = policy.compute_loss(batch, prior_weight=0.5)
    assert {"loss", "action_loss", "prior_loss"} <= set(out0)
    assert torch.allclose(out0["loss"], out0["action_loss"])
    assert torch.allclose(out1["loss"], out1["action_loss"] + 0.5 * out1["prior_loss"])
    # Uniform attention over 100 cells costs log(100) at the target cell.
    assert out1["prior_loss"] > 0 and out1["prior_loss"] < 2 * math.log(100)


def test_config_rejects_bad_values_naming_the_field():
    with pytest.raises(ValidationError, match="inference_steps"):
        HeadConfig(inference_steps=0)
    with pytest.raises(ValidationError, match="does not fit"):
        HeadConfig(kind="flow", sampler="ddim")
    with pytest.raises(ValidationError, match="unknown_field"):
        PolicyConfig(unknown_field=1)


def test_ddim_clip_last_false_leaves_only_the_final_estimate_unclipped():
    """Distillation regresses on the last clean estimate unclipped; the earlier ones are
    clipped as they are when served, or the student learns another trajectory."""
    sampler = DiffusionSampler(100, clip_sample=True)
    noise = torch.randn(3, 16, 10, generator=torch.Generator().manual_seed(0))

    def net(x, t, cond):  # an epsilon that throws every clean estimate past the clip bounds
        return -3.0 * x

    served = sampler.sample(net, None, noise, "ddim", 2, start=80)
    raw = sampler.sample(net, None, noise, "ddim", 2, start=80, clip_last=False)
    assert served.abs().max() <= 1 and raw.abs().max() > 1
    torch.testing.assert_close(raw.clamp(-1, 1), served)
    ab = sampler.alphas_cumprod.tolist()
    x0 = ((noise + 3 * math.sqrt(1 - ab[80]) * noise) / math.sqrt(ab[80])).clamp(-1, 1)  # the first step, clipped
    eps = (noise - math.sqrt(ab[80]) * x0) / math.sqrt(1 - ab[80])
    x40 = math.sqrt(ab[40]) * x0 + math.sqrt(1 - ab[40]) * eps
    torch.testing.assert_close(raw, (x40 + 3 * math.sqrt(1 - ab[40]) * x40) / math.sqrt(ab[40]))
