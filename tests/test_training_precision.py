"""``precision: bfloat16_encoder``: the vision encoder trains under bfloat16 autocast, the
diffusion head and its loss in float32, and inference stays float32."""

import pytest
import torch
from helpers.training import small_policy_and_batch

from model.policy import FocusPoolPolicy
from training.config import arithmetic


def _dtypes_seen(policy: FocusPoolPolicy) -> tuple[dict[str, list[torch.dtype]], list]:
    seen: dict[str, list[torch.dtype]] = {"trunk": [], "denoiser": []}
    cam = policy.cfg.encoder.cameras[0]
    hooks = [
        policy.encoder.backbones[cam].register_forward_hook(lambda m, i, o: seen["trunk"].append(o.dtype)),
        policy.denoiser.register_forward_hook(lambda m, i, o: seen["denoiser"].append(o.dtype)),
    ]
    return seen, hooks


def _loss_and_grads(policy: FocusPoolPolicy, batch: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    policy.zero_grad(set_to_none=True)
    torch.manual_seed(5)  # the same diffusion noise and timesteps for both arithmetics
    loss = policy.compute_loss(batch)["loss"]
    loss.backward()
    return loss.detach(), {n: p.grad for n, p in policy.named_parameters() if p.grad is not None}


@pytest.mark.slow  # over a second: out of the fast subset
def test_the_encoder_runs_in_bfloat16_and_the_head_and_loss_in_float32():
    policy, batch = small_policy_and_batch()
    loss32, grads32 = _loss_and_grads(policy, batch)
    seen, hooks = _dtypes_seen(policy)
    policy.encoder_autocast = torch.bfloat16
    loss16, grads16 = _loss_and_grads(policy, batch)
    assert seen["trunk"] and set(seen["trunk"]) == {torch.bfloat16}
    assert seen["denoiser"] and set(seen["denoiser"]) == {torch.float32}
    assert loss16.dtype == torch.float32
    # another arithmetic, so another loss, but the same loss to bfloat16's resolution
    assert loss16 != loss32
    torch.testing.assert_close(loss16, loss32, rtol=5e-2, atol=1e-3)
    assert grads16.keys() == grads32.keys()
    assert all(g.dtype == torch.float32 and torch.isfinite(g).all() for g in grads16.values())
    # the head's gradients come from a float32 head fed a bfloat16-rounded condition: close
    head = [n for n in grads32 if n.startswith("denoiser.")]
    assert head
    for name in head:
        torch.testing.assert_close(grads16[name], grads32[name], rtol=0.1, atol=2e-3, msg=name)
    for h in hooks:
        h.remove()


def test_inference_stays_float32_with_the_encoder_scope_set():
    policy, batch = small_policy_and_batch()
    policy.encoder_autocast = torch.bfloat16
    seen, hooks = _dtypes_seen(policy)
    action, _ = policy.eval().predict_action(batch["obs"])
    assert set(seen["trunk"]) == {torch.float32} and action.dtype == torch.float32
    for h in hooks:
        h.remove()


@pytest.mark.parametrize(("precision", "device", "expected"), [
    ("auto", "cpu", "float32"), ("auto", "cuda", "bfloat16"), ("float32", "cuda", "float32"),
    ("bfloat16", "cpu", "bfloat16"), ("bfloat16_encoder", "cpu", "bfloat16_encoder"),
    ("bfloat16_encoder", "cuda", "bfloat16_encoder"),
])
def test_the_arithmetic_a_precision_setting_names(precision, device, expected):
    assert arithmetic(precision, device) == expected
