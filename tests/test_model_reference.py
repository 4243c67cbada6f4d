"""The optimised FocusPool against the reference forward it replaces (model/reference.py):
outputs and gradients equal to float tolerance, for FocusPool and AFA at every stage,
alone and inside the whole training loss."""

import copy

import pytest
import torch
from helpers.training import small_policy_and_batch

from model.pooling import FocusPool
from model.reference import focuspool_forward, reference_pooling

#: ResNet-18 stage: (channels, grid side) for a 76 x 76 image
STAGE_SHAPES = {"l1": (64, 19), "l2": (128, 10), "l3": (256, 5), "l4": (512, 3)}
VARIANTS = {"focuspool": {}, "afa": {"refine_steps": 1, "state_conditioning": False}}


def _grads(module, *inputs):
    """Every parameter's gradient by name, then the inputs' (None where an input, such as
    AFA's state, does not reach the output)."""
    return {n: p.grad for n, p in module.named_parameters()}, [x.grad for x in inputs]


@pytest.mark.parametrize("stage", sorted(STAGE_SHAPES))
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_focuspool_matches_the_reference_forward_and_backward(stage, variant):
    channels, side = STAGE_SHAPES[stage]
    torch.manual_seed(0)
    fast = FocusPool(channels, **VARIANTS[variant]).double().train()
    # larger weights than the init, so that attention and FiLM are far from uniform
    with torch.no_grad():
        for p in fast.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    ref = copy.deepcopy(fast)
    feats = torch.randn(3, channels, side, side, dtype=torch.float64, requires_grad=True)
    cond = torch.randn(3, 4, dtype=torch.float64, requires_grad=True)
    feats_ref = feats.detach().clone().requires_grad_()
    cond_ref = cond.detach().clone().requires_grad_()

    torch.manual_seed(1)  # the same conditioning noise in both
    out = fast(feats, cond)
    torch.manual_seed(1)
    expected = focuspool_forward(ref, feats_ref, cond_ref)
    assert out.attention.std() > 1e-3  # not a uniform attention, which would hide a wrong key path
    torch.testing.assert_close(out.feature, expected.feature, rtol=1e-9, atol=1e-11)
    torch.testing.assert_close(out.attention, expected.attention, rtol=1e-9, atol=1e-11)

    weight = torch.randn_like(out.feature)
    ((out.feature * weight).sum() + (out.attention ** 2).sum()).backward()
    ((expected.feature * weight).sum() + (expected.attention ** 2).sum()).backward()
    (params, inputs), (ref_params, ref_inputs) = _grads(fast, feats, cond), _grads(ref, feats_ref, cond_ref)
    assert all(g is not None for g in params.values())  # every weight trains on both paths
    for name, g in params.items():
        torch.testing.assert_close(g, ref_params[name], rtol=1e-8, atol=1e-10, msg=name)
    assert (inputs[1] is None) == (variant == "afa") == (ref_inputs[1] is None)
    for g, w in zip(inputs, ref_inputs):
        if w is not None:
            torch.testing.assert_close(g, w, rtol=1e-8, atol=1e-10)


def test_the_training_loss_and_its_gradients_match_under_the_reference_switch():
    """The whole policy in float32, the arithmetic training runs in: the switch reaches
    every camera's pool, and loss and gradients agree to float32 tolerance."""
    policy, batch = small_policy_and_batch("focuspool", "l2")
    cfg = policy.cfg

    def loss_and_grads():
        policy.zero_grad(set_to_none=True)
        torch.manual_seed(5)
        loss = policy.compute_loss(batch)["loss"]
        loss.backward()
        return loss.detach(), {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}

    loss, grads = loss_and_grads()
    with reference_pooling(policy) as switched:
        assert switched == len(cfg.encoder.cameras)
        assert all(pool.forward.__func__ is focuspool_forward for pool in policy.encoder.pools.values())
        ref_loss, ref_grads = loss_and_grads()
    assert "forward" not in vars(policy.encoder.pools[cfg.encoder.cameras[0]])  # switched back
    torch.testing.assert_close(loss, ref_loss, rtol=1e-5, atol=1e-6)
    assert grads.keys() == ref_grads.keys()
    for name in grads:
        torch.testing.assert_close(grads[name], ref_grads[name], rtol=1e-3, atol=1e-5, msg=name)
