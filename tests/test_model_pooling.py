import numpy as np
import pytest
import torch

from model.config import EncoderConfig, PoolingConfig
from model.encoder import ObservationEncoder
from model.pooling import FocusPool
from model.resnet import STAGES

METHODS = ("focuspool", "afa", "avgpool", "spatial_softmax", "rcp")
GRID = {"l1": 19, "l2": 10, "l3": 5, "l4": 3}


@pytest.mark.parametrize("stage", STAGES)
@pytest.mark.parametrize("method", METHODS)
def test_encoder_shapes_for_every_stage_and_method(stage, method):
    cfg = EncoderConfig(stage=stage, pooling=PoolingConfig(method=method))
    enc = ObservationEncoder(cfg, state_dim=10).eval()
    images = {cam: torch.rand(2, 2, 3, 76, 76) for cam in cfg.cameras}
    with torch.no_grad():
        out = enc.encode_sequence(images, torch.randn(2, 2, 10))
    assert out.features.shape == (2, 2, 256)
    if method == "avgpool":
        assert out.attention == {}
    else:
        g = GRID[stage]
        assert set(out.attention) == set(cfg.cameras)
        for attn in out.attention.values():
            assert attn.shape == (2, 2, g, g)
            assert (attn >= 0).all()
            assert torch.allclose(attn.sum(dim=(-1, -2)), torch.ones(2, 2), atol=1e-5)


def test_focuspool_parameter_count_matches_reference():
    def core(pool):  # the reference counts everything but the final 128 -> 128 projection
        return sum(p.numel() for p in pool.parameters()) - sum(p.numel() for p in pool.out.parameters())

    assert abs(core(FocusPool(128)) - 1.78e6) < 0.01e6
    assert abs(core(FocusPool(64)) - 1.71e6) < 0.01e6


def _feature_map(seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(3, 128, 10, 10, generator=g)


def test_state_changes_focuspool_attention_but_not_afa():
    torch.manual_seed(0)
    feats = _feature_map()
    s1, s2 = torch.zeros(3, 4), torch.ones(3, 4) * 0.8
    fp = FocusPool(128).eval()
    # Large enough FiLM weights that the state visibly moves the query.
    with torch.no_grad():
        for p in fp.state_film.parameters():
            p.mul_(20)
    a1, a2 = fp(feats, s1).attention, fp(feats, s2).attention
    assert (a1 - a2).abs().max() > 1e-4
    afa = FocusPool(128, refine_steps=1, state_conditioning=False).eval()
    assert afa.state_film is None and afa.refine_film is None
    assert torch.equal(afa(feats, s1).attention, afa(feats, s2).attention)


def test_refinement_steps_change_the_context():
    torch.manual_seed(0)
    fp = FocusPool(128, refine_steps=3).eval()
    with torch.no_grad():
        for p in fp.refine_film.parameters():
            p.mul_(20)
    feats, cond = _feature_map(1), torch.randn(3, 4)
    three = fp(feats, cond).feature
    fp.refine_steps = 1
    one = fp(feats, cond).feature
    assert (three - one).abs().max() > 1e-5


def test_gradients_reach_query_film_networks_and_backbone():
    cfg = EncoderConfig(stage="l2")
    enc = ObservationEncoder(cfg, state_dim=10).train()
    images = {cam: torch.rand(2, 2, 3, 76, 76) for cam in cfg.cameras}
    out = enc.encode_sequence(images, torch.randn(2, 2, 10))
    (out.features.square().mean() + sum(a.square().sum() for a in out.attention.values())).backward()
    for cam in cfg.cameras:
        pool = enc.pools[cam]
        grads = {
            "query_tokens": pool.query_tokens.grad,
            "state_film": pool.state_film[0].weight.grad,
            "refine_film": pool.refine_film[0].weight.grad,
            "backbone": enc.backbones[cam].conv1.weight.grad,
        }
        for name, g in grads.items():
            assert g is not None and g.abs().sum() > 0, f"{cam}: no gradient at {name}"


def test_rcp_aligns_with_a_momentum_encoder_and_a_queue_of_negatives():
    from model.pooling import RobotCentricPool

    torch.manual_seed(0)
    pool = RobotCentricPool(32, queue_size=6, momentum=0.9).train()
    assert torch.equal(pool.key_momentum.weight, pool.key.weight)  # starts as a copy
    assert not any(p.requires_grad for p in pool.key_momentum.parameters())
    opt = torch.optim.SGD([p for p in pool.parameters() if p.requires_grad], lr=1.0)
    feats, cond = torch.randn(4, 32, 3, 3), torch.randn(4, 4)
    queue0 = pool.queue.clone()
    out = pool(feats, cond)
    # the four picked locations' slow keys entered the queue, the rest is untouched
    assert int(pool.queue_ptr) == 4 and (pool.queue != queue0).any(1).sum() == 4
    assert out.aux_loss is not None and torch.isfinite(out.aux_loss)
    (out[0].pow(2).mean() + out.aux_loss).backward()  # the policy's loss reaches the keys through the readout
    opt.step()
    gap = (pool.key.weight - pool.key_momentum.weight).abs().max()
    assert gap > 0  # the online keys moved, the slow ones did not (no gradient)
    pool(feats, cond)  # the next step pulls the slow encoder 10% of the way, and wraps the queue
    assert (pool.key.weight - pool.key_momentum.weight).abs().max() < gap and int(pool.queue_ptr) == 2
    assert pool.eval()(feats, cond).aux_loss is None  # inference has no contrastive term


def test_crop_baseline_zooms_where_its_heatmap_points():
    from model.pooling import CropPool, zoom_crop

    img = torch.zeros(1, 3, 76, 76)
    img[:, :, 16:24, 51:59] = 1.0  # an 8x8 patch centred on pixel (row 19.5, col 54.5)
    centre = torch.tensor([[(55.0 / 76) * 2 - 1, (20.0 / 76) * 2 - 1]])
    crop = zoom_crop(img, centre, 4.0)
    assert crop.shape == img.shape
    assert crop[0, :, 28:48, 28:48].mean() > 0.9  # 4x: the patch fills the middle of the crop
    assert crop[0, :, :8, :8].abs().max() < 1e-6 and crop[0, :, -8:, -8:].abs().max() < 1e-6

    torch.manual_seed(0)
    pool = CropPool(16, out_dim=8).eval()
    with torch.no_grad():
        pool.heat.weight.zero_()
        pool.heat.weight[0, 0] = 50.0  # the heatmap follows feature channel 0
    feats = torch.zeros(1, 16, 10, 10)
    feats[0, 0, 2, 7] = 1.0  # a peak in cell (row 2, col 7)
    out = pool(feats, torch.zeros(1, 4), img)
    assert out.feature.shape == (1, 8) and out.aux_loss is None
    assert out.attention.shape == (1, 10, 10) and out.attention[0, 2, 7] > 0.99
    # the pick is that cell's centre: x = (2*7 + 1)/10 - 1 = 0.5, y = (2*2 + 1)/10 - 1 = -0.5
    seen = {}
    pool.trunk.register_forward_pre_hook(lambda m, args: seen.setdefault("crop", args[0]))
    pool(feats, torch.zeros(1, 4), img)
    np.testing.assert_allclose(seen["crop"].numpy(), zoom_crop(img, torch.tensor([[0.5, -0.5]]), 4.0).numpy(),
                               atol=1e-2)


@pytest.mark.slow  # over a second: out of the fast subset
def test_crop_baseline_trains_on_crops_at_the_target_and_infers_at_its_pick():
    """As RVT-2 trains its second stage: in training the crop sits at the attention target
    (moved by uniform noise) where there is one; at inference always at the heatmap's pick."""
    from model.pooling import CropPool

    n = 64
    coords = (2 * torch.arange(76, dtype=torch.float32) + 1) / 76 - 1  # pixel centres in [-1, 1]
    img = torch.zeros(n, 3, 76, 76)
    img[:, 0] = coords[None, :]  # channel 0 reads x, channel 1 reads y: a crop's centre says where it was cut
    img[:, 1] = coords[:, None]
    feats = torch.zeros(n, 16, 10, 10)
    feats[:, 0, 2, 7] = 1.0  # the heatmap picks cell (2, 7): x 0.5, y -0.5

    def centres(pool, focus):
        seen = {}
        hook = pool.trunk.register_forward_pre_hook(lambda m, args: seen.setdefault("crop", args[0]))
        pool(feats, torch.zeros(n, 4), img, focus)
        hook.remove()
        return seen["crop"][:, :2, 37:39, 37:39].mean(dim=(2, 3))  # (x, y) at each crop's centre

    point = torch.tensor([0.3, -0.2]).repeat(n, 1)
    valid = torch.ones(n)
    valid[0] = 0.0  # no target in this frame: the pick
    for jitter in (0.0, 0.05):
        torch.manual_seed(0)
        pool = CropPool(16, out_dim=8, target_jitter=jitter)
        with torch.no_grad():
            pool.heat.weight.zero_()
            pool.heat.weight[0, 0] = 50.0
        got = centres(pool.train(), (point, valid))
        np.testing.assert_allclose(got[0].numpy(), [0.5, -0.5], atol=2e-2)
        off = (got[1:] - point[1:]).abs()
        assert off.max() <= jitter + 1e-3
        if jitter:
            assert off.max() > jitter / 2 and got[1:].std(dim=0).min() > jitter / 4  # noise, within bounds
        np.testing.assert_allclose(centres(pool.eval(), (point, valid)).numpy(), np.tile([0.5, -0.5], (n, 1)),
                                   atol=2e-2)
    # without a jitter setting the crop follows the pick in training too
    plain = CropPool(16, out_dim=8, target_jitter=None).train()
    with torch.no_grad():
        plain.heat.weight.zero_()
        plain.heat.weight[0, 0] = 50.0
    np.testing.assert_allclose(centres(plain, (point, valid)).numpy(), np.tile([0.5, -0.5], (n, 1)), atol=2e-2)
