"""The typed settings of every visual_meas stage and their loaders, in one light module.

Each model holds the defaults, with units in the comments; the packaged presets under
configs/visual_meas/ hold only deviations from them. Importing this module pulls in pydantic and
numpy only (no torch, scipy, OpenCV), so a command checks its config before it loads the heavy
libraries its stage needs.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import numpy as np
from pydantic import Field, PositiveFloat, field_validator, model_serializer

from da4ad.io.config import StrictModel, load_preset, packaged_config, validate


# ---- N/A limits and the accuracy score (calibration) ---------------------------------------------

class StdLimit(StrictModel):
    """Per-axis standard deviation limits (None: no limit on that axis)."""

    x_m: float | None = Field(None, gt=0.0)  # m, longitudinal
    y_m: float | None = Field(None, gt=0.0)  # m, lateral
    yaw_deg: float | None = Field(None, gt=0.0)  # deg

    def values(self) -> tuple[float, float, float]:
        """(x m, y m, yaw rad), inf where unlimited."""
        return (self.x_m or math.inf, self.y_m or math.inf,
                math.radians(self.yaw_deg) if self.yaw_deg else math.inf)


# The N/A check for weights whose JSON names no limits: the coarse level only, at about the 95th
# percentiles of good training frames.
DEFAULT_NA_MAX_STD = (StdLimit(x_m=0.8, y_m=0.6, yaw_deg=1.1),)


@dataclass(frozen=True)
class AccuracyScales:
    """How an N/A rule's kept frames are scored: the sum of their horizontal, lateral (m) and yaw
    (deg) RMS, each over its scale (the issue's one-camera targets: 0.10 m, 0.05 m, 0.10 deg)."""

    rms_m: float = 0.10
    lateral_rms_m: float = 0.05
    yaw_rms_deg: float = 0.10

    def score(self, row: dict[str, float]) -> float:
        """Lower is more accurate; NaN when the rule keeps nothing."""
        return (row["rms_m"] / self.rms_m + row["lateral_rms_m"] / self.lateral_rms_m
                + row["yaw_rms_deg"] / self.yaw_rms_deg)


# ---- network (model.default_conf, the weights' WFM conf) -----------------------------------------

Norm = Literal["batch", "group", "none"]
Scale = Literal[2, 4, 8]
NORMS: tuple[Norm, ...] = get_args(Norm)
SCALES: tuple[Scale, ...] = get_args(Scale)


class WfmLevelConf(StrictModel):
    """One cascade level of the WFM conf in a weights file (matching.default_conf documents it)."""

    scale: int  # an LFE scale
    n_x: int = Field(ge=2, le=64)  # grid nodes per axis
    n_y: int = Field(ge=2, le=64)
    n_yaw: int = Field(ge=2, le=64)
    range_x_m: float = Field(gt=0.0, le=100.0)  # m, half-width
    range_y_m: float = Field(gt=0.0, le=100.0)  # m
    range_yaw_deg: float = Field(gt=0.0, le=180.0)  # deg


# ---- localizer -----------------------------------------------------------------------------------

class LocalizerConfig(StrictModel):
    """Online settings: the defaults (configs/visual_meas/localizer.yaml holds deviations)."""

    cameras: list[str] | None = None  # use only these of the frames given (None: all given)
    max_map_distance_m: float = Field(10.0, gt=0.0)  # m, N/A beyond: no map frame near the prior
    max_map_yaw_diff_deg: float = Field(45.0, gt=0.0, le=180.0)  # deg, map frame heading vs prior
    min_keypoints: int = Field(12, ge=1)  # per scale, projecting into the online images at the prior
    min_image_std: float = Field(3.0, ge=0.0)  # grey levels (0-255): below, the image is blank
    max_saturated_fraction: float = Field(0.95, gt=0.0, le=1.0)  # pixels at <= 2 or >= 253
    marginalization: Literal["reduce", "weighted"] = "reduce"  # online: the paper's reduce average
    own_camera_only: bool = True  # match a keypoint only in the camera that mapped it
    # Limits on each cascade level's marginal std (raw, before calibration), coarse to fine: the
    # paper's N/A check. A flat or bimodal coarse volume means the match failed; a flat middle
    # level means the coarse level's basin was wrong, and the fine level is then confidently off.
    # None: the limits the weights' JSON names (calibration.na_max_std, from `da4ad calibrate` with
    # calibration.na_search.apply), else DEFAULT_NA_MAX_STD.
    na_max_std: list[StdLimit] | None = None
    extra_floor: StdLimit = StdLimit()  # added std floor per axis, before calibration
    calibration_factor: float | None = Field(None, gt=0.0)  # None: the weights' JSON (1.0 if none)
    num_threads: int = Field(1, ge=1)  # torch CPU threads: the CLI or the host applies them, never the Localizer
    device: str = "cpu"  # "cpu", "cuda" or "auto"
    # The LFE's arithmetic: bfloat16 runs its layers under torch.autocast (faster on CPUs with
    # native bf16, AMX or AVX512-BF16; docs/latency.md); matching stays float32. auto: bfloat16
    # where the CPU has it natively, float32 elsewhere.
    lfe_precision: Literal["auto", "float32", "bfloat16"] = "auto"
    map_cache_frames: int = Field(4, ge=1)  # decoded map frames kept


def load_localizer_config(path: str | Path | None = None, overrides: dict | None = None) -> LocalizerConfig:
    """The packaged configs/visual_meas/localizer.yaml or a user file, with overrides on top."""
    return load_preset(LocalizerConfig, path, "visual_meas/localizer.yaml", overrides)


# ---- mapping (build-map) -------------------------------------------------------------------------

class VisibilityConfig(StrictModel):
    """The coarse z-buffer that decides which LiDAR points a camera sees."""

    min_depth_m: float = Field(1.0, gt=0.0)  # m, nearer points are dropped (car body, noise)
    max_depth_m: float = Field(80.0, gt=0.0)  # m, farther points are dropped (few pixels, weak geometry)
    cell_px: int = Field(4, ge=1)  # px, edge of a z-buffer cell (about the LiDAR's beam gap)
    window_cells: int = Field(3, ge=1)  # cells, the min-filter window (odd): occluders this wide count
    depth_tolerance_m: float = Field(0.3, ge=0.0)  # m, a point survives when depth <= nearest + tol
    depth_tolerance_rel: float = Field(0.05, ge=0.0)  # plus this fraction of the nearest depth


class MappingConfig(StrictModel):
    """``build-map`` settings: the defaults (configs/visual_meas/mapping.yaml holds deviations)."""

    spacing_m: float = Field(3.0, gt=0.0)  # m of travel between map frames
    cameras: list[str] = ["front"]  # cameras stored per map frame
    keypoints: Literal["wfps", "fps", "topk", "random"] = "wfps"  # AKS method (paper: WFPS)
    keypoints_per_scale: int = Field(64, ge=1)  # M per camera and scale
    num_candidates: int = Field(1024, ge=1)  # K random candidates before (W)FPS
    keypoint_space: Literal["pixel", "world"] = "pixel"  # distance of (W)FPS
    visibility: VisibilityConfig = VisibilityConfig()
    sift: bool = True  # also store the SIFT baseline's features
    sift_features: int = Field(400, ge=10)  # SIFT features kept per map image (strongest with LiDAR depth)
    seed: int = 0  # keypoint selection seed (per frame and scale streams derive from it)
    num_threads: int = Field(1, ge=1)  # torch CPU threads: the CLI applies them (da4ad.runtime), not build-map
    device: str = "cpu"  # "cpu", "cuda" or "auto"
    max_frames: int | None = Field(None, ge=1)  # stop after this many map frames (tests)
    start_s: float | None = None  # s after the log's start: map only [start_s, end_s)
    end_s: float | None = None


PRESETS: dict[str, dict] = {
    "wfps": {"keypoints": "wfps"},  # the paper's map generation
    "fps": {"keypoints": "fps"},  # Table 2 ablation (no attention in the selection)
    "topk": {"keypoints": "topk"},  # top-K ablation
    "rig3": {"cameras": ["front", "front_left", "front_right"]},
}


def load_mapping_config(path: str | Path | None = None, overrides: dict | None = None) -> MappingConfig:
    """The packaged configs/visual_meas/mapping.yaml or a user file, with overrides on top."""
    return load_preset(MappingConfig, path, "visual_meas/mapping.yaml", overrides)


# ---- training data (dataset) ---------------------------------------------------------------------

class SplitConfig(StrictModel):
    """The held-out route segment."""

    held_out_fraction: float = Field(0.3, ge=0.0, lt=1.0)  # last share of the route by arc length
    held_out_margin_m: float = Field(60.0, ge=0.0)  # m, training frames end this far before it


class DataConfig(StrictModel):
    """What the training cache holds (every key documented here, with its unit; the packaged
    configs/visual_meas/train.yaml holds only deviations)."""

    cameras: list[str] = ["front"]  # cameras whose images become pairs (map camera = online camera)
    map_spacing_m: float = Field(3.0, gt=0.0)  # m between map frames (as build-map)
    online_spacing_m: float = Field(2.0, gt=0.0)  # m between cached online frames per trial
    trials: list[int] | None = None  # online trials (None: every trial of the manifest but 0)
    split: SplitConfig = SplitConfig()
    visibility: VisibilityConfig = VisibilityConfig()


class SamplerConfig(StrictModel):
    """How pairs are drawn."""

    prior_range_m: float = Field(1.6, gt=0.0)  # m, truth offsets uniform in +-this (x and y)
    prior_range_deg: float = Field(1.6, gt=0.0)  # deg, truth yaw offsets uniform in +-this
    keypoints_per_scale: int = Field(64, ge=1)  # M, FPS picks per scale
    num_candidates: int = Field(1024, ge=1)  # K random candidates before FPS
    max_map_distance_m: float = Field(10.0, gt=0.0)  # m, no pair without a map frame this near
    min_candidates: int = Field(64, ge=1)  # map frames with fewer visible LiDAR pixels are skipped
    brightness: float = Field(0.15, ge=0.0)  # online image gain jitter +- (photometric augmentation)
    contrast: float = Field(0.15, ge=0.0)  # online image contrast jitter +-


# ---- calibration (calibrate) ---------------------------------------------------------------------

class NaSearchConfig(StrictModel):
    """The grid of N/A limits ``da4ad calibrate`` scores on calibration frames never trained on
    (null in a list: that level unchecked). Of the rules that keep at least as many frames as the
    configured check (less ``availability_slack_pct``), the most accurate one is chosen
    (accuracy: the sum of the kept frames' horizontal, lateral and yaw RMS, each over its scale)
    and recorded; with ``apply`` it goes into the weights' JSON (``calibration.na_max_std``)."""

    enabled: bool = True  # run the search and record it (calibration.na_search in the JSON)
    apply: bool = False  # also write the chosen limits (calibration.na_max_std, which the localizer then
    # takes) and fit the factor on the frames they accept; off: the configured check stays (why:
    # docs/na-check.md and docs/decisions.md)
    # factors on the coarse limits of DEFAULT_NA_MAX_STD
    coarse_scales: list[PositiveFloat | None] = Field([1.0, 1.2, 1.5, None], min_length=1)
    middle_m: list[PositiveFloat | None] = Field([0.20, 0.22, 0.24, 0.26, 0.28, 0.30, None],
                                                 min_length=1)  # m, x and y of the middle level(s)
    middle_yaw_deg: list[PositiveFloat | None] = Field([0.4, 0.5, 0.6, None], min_length=1)  # deg
    fine_m: list[PositiveFloat | None] = Field([0.08, 0.09, 0.10, None], min_length=1)  # m, x and y, final level
    availability_slack_pct: float = Field(0.0, ge=0.0, le=100.0)  # points of availability a rule may give up
    rms_scale_m: float = Field(0.10, gt=0.0)  # accuracy scales: horizontal RMS, m
    lateral_scale_m: float = Field(0.05, gt=0.0)  # lateral RMS, m
    yaw_scale_deg: float = Field(0.10, gt=0.0)  # yaw RMS, deg

    def rules(self, levels: int) -> np.ndarray:
        """(M, levels, 3) candidate limits (m, m, rad; inf: unchecked): coarse x candidates,
        the middle levels (x = y, yaw), the final level (x = y)."""
        def inf(v: float | None) -> float:
            return math.inf if v is None else float(v)
        coarse = np.array(DEFAULT_NA_MAX_STD[0].values())
        out = []
        for c, m, my, f in itertools.product(self.coarse_scales, self.middle_m, self.middle_yaw_deg, self.fine_m):
            rule = np.full((levels, 3), math.inf)
            rule[0] = coarse * inf(c)
            rule[1:levels - 1] = [inf(m), inf(m), math.radians(inf(my))]
            if levels > 1:
                rule[levels - 1, :2] = inf(f)
            out.append(rule)
        return np.unique(np.array(out), axis=0)  # fewer levels: duplicate rules collapse

    def scales(self) -> AccuracyScales:
        """The accuracy score's scales."""
        return AccuracyScales(self.rms_scale_m, self.lateral_scale_m, self.yaw_scale_deg)


class CalibrationConfig(StrictModel):
    """The covariance calibration after training."""

    frames: int = Field(600, ge=0)  # pairs localized for the fit (0: skip)
    method: Literal["mean", "median", "quantile", "spread"] = "spread"  # see calibration.py
    segment: Literal["training", "validation"] = "training"  # where the pairs come from: the
    # training segment or the margin strip before the held-out segment (never trained on)
    data_dir: str | None = None  # a calibration data set of its own (another town, never trained
    # on): when given, the pairs come from its whole route and ``segment`` is not used
    spacing_m: float = Field(1.0, gt=0.0)  # m between cached online frames of the validation strip
    seed_offset: int = 1_000_003  # pairs drawn from seed + this (not the training stream)
    na_search: NaSearchConfig = NaSearchConfig()  # N/A limits chosen on frames never trained on


# ---- training (train) ----------------------------------------------------------------------------

class OptimConfig(StrictModel):
    """Optimizer and schedule."""

    lr: float = Field(1e-3, gt=0.0)  # Adam learning rate after warm-up
    min_lr: float = Field(2e-5, ge=0.0)  # cosine decay floor at the last iteration
    warmup: int = Field(100, ge=0)  # iterations of linear warm-up
    weight_decay: float = Field(0.0, ge=0.0)  # L2 (Adam's weight_decay)
    grad_clip: float = Field(10.0, gt=0.0)  # max global gradient norm


class LossConfig(StrictModel):
    """Weights of the paper's losses (eqs. 3-5) at every cascade level."""

    alpha: float = Field(1.0, ge=0.0)  # absolute loss weight (eq. 3)
    beta: float = Field(1.0, ge=0.0)  # concentration loss weight (eq. 4)
    C: float = 1.0  # similarity hinge constant (eq. 5)
    similarity_weight: float = Field(1.0, ge=0.0)  # scales eq. 5 (the paper: 1)
    yaw_in_degrees: bool = True  # yaw terms in degrees (balances them with the metre terms)


_Width = Annotated[int, Field(ge=1, le=4096)]  # channels


class _Overrides(StrictModel):
    """Overrides of a network's ``default_conf``: a key left None keeps the default (which that
    module documents); only the keys given are written back (the dump of no override is {})."""

    @model_serializer(mode="wrap")
    def _given_only(self, handler: Any) -> dict[str, Any]:
        return {k: v for k, v in handler(self).items() if v is not None}

    def conf(self) -> dict[str, Any]:
        """The keys given, as the network's conf dict takes them."""
        return {k: v for k, v in self.model_dump().items() if v is not None}


class LfeOverrides(_Overrides):
    """Overrides of model.default_conf (the LFE's architecture)."""

    encoder_channels: tuple[_Width, _Width, _Width, _Width] | None = None  # channels of stages 1..4
    decoder_channels: _Width | None = None  # channels of every decoder level
    head_channels: _Width | None = None  # hidden channels of each head
    descriptor_dim: int | None = Field(None, ge=1, le=1024)  # D
    scales: list[Scale] | None = Field(None, min_length=1, max_length=len(SCALES))  # distinct
    norm: Norm | None = None  # normalization after each encoder conv
    normalize_descriptors: bool | None = None  # per-pixel L2 normalization of descriptors
    mean: tuple[float, float, float] | None = None  # input normalization per RGB channel (0..1 scale)
    std: tuple[float, float, float] | None = None  # per RGB channel, > 0
    init_seed: int | None = Field(None, ge=0)  # weight initialization seed

    @field_validator("scales")
    @classmethod
    def _distinct(cls, scales: list[int] | None) -> list[int] | None:
        if scales is not None and len(set(scales)) != len(scales):
            raise ValueError(f"scales must be distinct, got {scales}")
        return scales

    @field_validator("std")
    @classmethod
    def _positive(cls, std: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
        if std is not None and min(std) <= 0.0:
            raise ValueError(f"std must be > 0 per channel, got {std}")
        return std


class WfmOverrides(_Overrides):
    """Overrides of matching.default_conf (the cascade and its per-cell nets)."""

    levels: list[WfmLevelConf] | None = Field(None, min_length=1, max_length=8)  # coarse to fine
    marginalization: Literal["weighted", "reduce"] | None = None  # default of a call that names none
    cell_net: Literal["conv3d", "identity"] | None = None  # per-cell net
    cost_gain: float | None = Field(None, gt=0.0)  # slope of the initial cost map
    min_depth_m: float | None = Field(None, ge=0.0)  # m, nearer keypoints count as behind the camera
    detach_centres: bool | None = None  # no gradients through a level's inherited centre
    distance_eps: float | None = Field(None, gt=0.0)  # under the distance's square root
    init_seed: int | None = Field(None, ge=0)  # per-cell nets' initialization seed


class TrainConfig(StrictModel):
    """``da4ad train`` settings: the defaults (configs/visual_meas/train.yaml holds deviations)."""

    seed: int = 0  # pairs, keypoints and augmentation derive from it
    iterations: int = Field(18000, ge=1)  # optimizer steps
    batch_size: int = Field(1, ge=1)  # pairs per iteration
    data: DataConfig = DataConfig()
    sampler: SamplerConfig = SamplerConfig()
    optim: OptimConfig = OptimConfig()
    loss: LossConfig = LossConfig()
    lfe: LfeOverrides = LfeOverrides()  # overrides of model.default_conf
    wfm: WfmOverrides = WfmOverrides()  # overrides of matching.default_conf (levels, cost_gain, ...)
    marginalization: Literal["weighted", "reduce"] = "weighted"  # training: the paper's weighted average
    init_weights: str | None = None  # start from these weights (fine-tuning) instead of scratch
    checkpoint_every: int = Field(250, ge=1)  # iterations
    log_every: int = Field(10, ge=1)  # iterations between CSV rows (averages over the interval)
    num_threads: int = Field(2, ge=1)  # torch CPU threads: the CLI applies them (da4ad.runtime), not train
    device: str = "cpu"  # "cpu", "cuda" or "auto" (GPU when present)
    precision: Literal["float32", "bfloat16"] = "float32"  # the LFE's arithmetic (model.LFE.forward)
    calibration: CalibrationConfig = CalibrationConfig()
    mapping: MappingConfig = MappingConfig(sift=False)  # the calibration map (as build-map, no SIFT)


def load_train_config(path: str | Path | None = None, overrides: dict | None = None) -> TrainConfig:
    """The packaged configs/visual_meas/train.yaml or a user file, with overrides on top."""
    return load_preset(TrainConfig, path, "visual_meas/train.yaml", overrides)


# ---- evaluation (evaluate, localize) -------------------------------------------------------------

RIG3 = ["front", "front_left", "front_right"]


class PriorConfig(StrictModel):
    """The prior of every evaluated frame.

    uniform (default): every frame takes ground truth composed with a uniform offset (in the
    truth's body frame), the same for every method: each frame tests the whole coarse search
    range on its own.
    chained (the paper's protocol, its section 4.1): each method's own previous estimate (its
    prior where it said N/A) moved by the ground-truth increment and a white-noise offset, as
    an INS would predict it; the first frame of each trial takes a uniform offset.
    """

    mode: Literal["uniform", "chained"] = "uniform"
    range_m: float = Field(1.0, ge=0.0)  # m, dx and dy uniform in +-this
    range_deg: float = Field(1.0, ge=0.0)  # deg, dyaw uniform in +-this
    sigma_m: float = Field(0.05, ge=0.0)  # m/sqrt(s), increment noise density of dx, dy (chained)
    sigma_deg: float = Field(0.05, ge=0.0)  # deg/sqrt(s), increment noise density of dyaw (chained)


class EvaluateConfig(StrictModel):
    """``da4ad evaluate`` settings: the defaults (configs/visual_meas/evaluate.yaml holds deviations)."""

    trials: list[int] | None = None  # online trials (None: every trial but 0)
    frame_stride: int = Field(5, ge=1)  # every n-th camera frame of the held-out segment (10 Hz logs)
    max_frames_per_trial: int | None = Field(None, ge=1)  # cap per trial (None: all)
    seed: int = 0  # prior offsets
    prior: PriorConfig = PriorConfig()
    split: SplitConfig | None = None  # None: the split recorded in the weights' JSON
    one_camera: str = "front"  # the camera of the one-camera rows
    rig: list[str] = RIG3  # the cameras of the three-camera rows
    methods: list[Literal["da4ad_1cam", "da4ad_3cam", "sift_1cam", "sift_3cam"]] = [
        "da4ad_1cam", "da4ad_3cam", "sift_1cam", "sift_3cam"]
    table2: bool = True  # WFPS/FPS x weighted/reduce (one camera)
    localizer: dict[str, Any] = {}  # overrides of the packaged localizer config (LocalizerConfig keys)
    baseline: dict[str, Any] = {}  # overrides of baseline.default_conf


def load_evaluate_config(path: str | Path | None = None, overrides: dict | None = None) -> EvaluateConfig:
    """The packaged configs/visual_meas/evaluate.yaml or a user file, with overrides on top; its
    ``localizer`` overrides are checked as LocalizerConfig keys (an error names this file)."""
    return _localizer_keys_checked(load_preset(EvaluateConfig, path, "visual_meas/evaluate.yaml", overrides), path)


def _localizer_keys_checked(conf: EvaluateConfig, path: str | Path | None) -> EvaluateConfig:
    """``conf``, its ``localizer`` overrides validated as LocalizerConfig keys first, so that a bad
    one is named in the evaluate config that holds it (not in the packaged localizer preset)."""
    source = path or packaged_config("visual_meas/evaluate.yaml")
    validate(LocalizerConfig, conf.localizer, f"{source}: localizer")
    return conf


class DriftConfig(StrictModel):
    """The prior of a visual-only run."""

    mode: Literal["random_walk", "chained"] = "random_walk"  # see the module docstring
    sigma_m: float = Field(0.05, ge=0.0)  # m/sqrt(s), random-walk density of dx and dy
    sigma_deg: float = Field(0.05, ge=0.0)  # deg/sqrt(s), random-walk density of dyaw
    tau_s: float | None = Field(120.0, gt=0.0)  # s, Gauss-Markov time constant (None: pure random walk)
    initial_m: float = Field(0.3, ge=0.0)  # m, std of the initial dx, dy
    initial_deg: float = Field(0.3, ge=0.0)  # deg, std of the initial dyaw
    seed: int = 0
