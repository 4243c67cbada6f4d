"""Typed configuration of the policy network. Every default is the reference value."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

PoolingMethod = Literal["focuspool", "afa", "avgpool", "spatial_softmax", "rcp", "rvt2_crop"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PoolingConfig(_Strict):
    method: PoolingMethod = "focuspool"
    heads: int = Field(4, ge=1)
    head_dim: int = Field(128, ge=1)
    fourier_bands: int = Field(32, ge=1)
    fourier_max_freq: float = Field(16.0, gt=1.0)
    refine_steps: int = Field(3, ge=1, description="FocusPool query refinement steps (1 = none)")
    state_conditioning: bool = Field(True, description="FiLM the FocusPool query with the state")
    cond_noise_std: float = Field(0.01, ge=0.0, description="Gaussian noise on the query's state during training")
    keypoints: int = Field(32, ge=1, description="spatial softmax keypoints")
    rcp_queue: int = Field(1024, ge=1, description="RcP: negatives kept in the MoCo queue")
    rcp_momentum: float = Field(0.99, ge=0.0, lt=1.0, description="RcP: momentum of the key encoder")
    crop_zoom: float = Field(4.0, ge=1.0, description="RVT-2-style crop: zoom of the crop around the heatmap's pick")
    crop_target_jitter: float | None = Field(
        0.1, ge=0.0, description="RVT-2-style crop: in training, crop around the attention target's point (where "
                                 "valid) moved by uniform noise of this half-width, in the image's [-1, 1] "
                                 "coordinates (RVT-2's 2 x st_wpt_loc_aug over a scene 2 wide); null crops at the "
                                 "heatmap's pick in training too")
    out_dim: int = Field(128, ge=1)


class EncoderConfig(_Strict):
    cameras: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")
    image_hw: tuple[int, int] = (76, 76)
    stage: Literal["l1", "l2", "l3", "l4"] = "l2"
    norm: Literal["group", "batch"] = "group"
    pooling: PoolingConfig = PoolingConfig()
    state_feature_dim: int = 64
    frame_feature_dim: int = 256
    cond_indices: tuple[int, ...] = Field((0, 1, 2, 9), description="state entries that condition the query")


class HeadConfig(_Strict):
    kind: Literal["diffusion", "flow"] = "diffusion"
    down_dims: tuple[int, ...] = (512, 1024, 2048)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 128
    cond_predict_scale: bool = True
    num_train_timesteps: int = 100
    clip_sample: bool = True
    sampler: Literal["ddpm", "ddim", "flow"] = "ddim"
    inference_steps: int = Field(10, ge=1)
    #: DDIM's first timestep. None: the leading spacing, t = i * T / k (DDIM-5 of 100:
    #: 80, 60, 40, 20, 0). Given, the k steps are spaced evenly below it and the last is
    #: start / k (2 steps from 80: 80, 40): few-step sampling (docs/training.md, "Few steps")
    ddim_start: int | None = Field(None, ge=1)

    @model_validator(mode="after")
    def _sampler_fits_head(self) -> "HeadConfig":
        if (self.kind == "flow") != (self.sampler == "flow"):
            raise ValueError(f"sampler {self.sampler!r} does not fit head kind {self.kind!r}")
        if self.ddim_start is not None and self.sampler != "ddim":
            raise ValueError(f"ddim_start is a DDIM setting; the sampler is {self.sampler!r}")
        return self


class PolicyConfig(_Strict):
    encoder: EncoderConfig = EncoderConfig()
    head: HeadConfig = HeadConfig()
    state_dim: int = 10
    action_dim: int = 10
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    prior_keep_prob: float = Field(0.8, ge=0.0, le=1.0, description="chance a sample's prior term is kept")
    rcp_aux_weight: float = 0.1

    @model_validator(mode="after")
    def _check(self) -> "PolicyConfig":
        if any(i >= self.state_dim for i in self.encoder.cond_indices):
            raise ValueError("encoder.cond_indices must index into the state vector")
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError("n_obs_steps - 1 + n_action_steps must fit in horizon")
        return self
