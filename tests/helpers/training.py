"""Training configurations shared by the test modules."""

from training.config import build_config, parse_override


def smoke_cfg(data, out, **extra):
    """The smoke preset on ``data`` into ``out``, with ``extra`` as ``--set`` overrides."""
    overrides = [{"data": str(data), "out": str(out)}] + [parse_override(f"{k}={v}") for k, v in extra.items()]
    return build_config("smoke", overrides=overrides)


def small_policy_and_batch(method: str = "focuspool", stage: str = "l2", b: int = 2):
    """A training-mode policy with a small UNet (seeded) and a random batch of ``b``
    windows for its loss: for tests of the encoder's arithmetic and of its pools."""
    import torch

    from model.config import EncoderConfig, HeadConfig, PolicyConfig, PoolingConfig
    from model.policy import FocusPoolPolicy

    cfg = PolicyConfig(encoder=EncoderConfig(stage=stage, pooling=PoolingConfig(method=method)),
                       head=HeadConfig(down_dims=(16, 32, 64)))  # a small UNet: the encoder is what is tested
    torch.manual_seed(0)
    policy = FocusPoolPolicy(cfg).train()
    to = cfg.n_obs_steps
    batch = {"obs": {"images": {c: torch.rand(b, to, 3, 76, 76) for c in cfg.encoder.cameras},
                     "state": torch.randn(b, to, cfg.state_dim)},
             "action": torch.randn(b, cfg.horizon, cfg.action_dim)}
    return policy, batch
