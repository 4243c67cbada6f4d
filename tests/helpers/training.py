"""Training configurations shared by the test modules."""

from training.config import build_config, parse_override


def smoke_cfg(data, out, **extra):
    """The smoke preset on ``data`` into ``out``, with ``extra`` as ``--set`` overrides."""
    overrides = [{"data": str(data), "out": str(out)}] + [parse_override(f"{k}={v}") for k, v in extra.items()]
    return build_config("smoke", overrides=overrides)
