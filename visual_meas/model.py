"""DA4AD local feature embedding (LFE): an FPN-like encoder-decoder with descriptor and attention
heads at scales 2, 4 and 8, as in the paper's section "Local Feature Embedding".

Read top-down: ``default_conf`` (every key commented), then :class:`LFE` (the whole network),
then its building blocks. Weights files (safetensors, never pickle) are :mod:`.network`'s.

Architecture (paper, Fig. 3a; channel widths are ours, chosen for speed on 2 CPU cores):

- Encoder, 17 convolutional layers in 4 stages. Stage 1: two 3x3 convs at full resolution.
  Stages 2-4: a stride-2 3x3 conv followed by two residual blocks of two 3x3 convs each
  (1 + 2 * 2 = 5 layers per stage), so stage k has stride 2^(k-1): stages 2, 3, 4 sit at the
  output scales 2, 4, 8. 2 + 3 * 5 = 17. Residual blocks keep their width, so no 1x1 shortcut
  conv is needed and the encoder holds exactly 17 convolutions.
- Decoder: a 1x1 conv on stage 4 starts the top level (scale 8); each finer level is the
  element-wise AVERAGE of the bilinearly upsampled coarser level and a 1x1 lateral projection of
  the encoder stage of the same resolution (the projection makes the widths agree so that the
  average is defined).
- Heads, one pair per scale s: a descriptor head (3x3 conv, ReLU, 1x1 conv to D = 8, then
  per-pixel L2 normalization) and an attention head (3x3 conv, ReLU, 1x1 conv to 1, sigmoid).

Why the descriptors are L2-normalized per pixel: the matcher scores a candidate pose by the
total L2 distance between map and online descriptors. With unit descriptors that distance lies
in [0, 2] whatever the image, so (i) the per-cell net of the matcher sees a bounded, comparable
input, (ii) the similarity loss cannot be satisfied trivially by shrinking every descriptor
towards zero, and (iii) a global gain change of the features (exposure, contrast) does not change
the cost.
"""

from __future__ import annotations

import logging
import platform
import time
import warnings
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from da4ad.io.errors import ConfigError, InputError

from .config import NORMS, SCALES

log = logging.getLogger(__name__)

default_conf: dict[str, Any] = {
    # Output widths of encoder stages 1..4 (stage k has stride 2^(k-1)). Small on purpose: every
    # camera frame is embedded online on a car's CPU (docs/latency.md).
    "encoder_channels": (8, 16, 32, 64),
    # Width of every decoder level; laterals project encoder features to it so the element-wise
    # average of upsampled and lateral features is defined.
    "decoder_channels": 32,
    # Hidden width of the 3x3 conv that starts each head.
    "head_channels": 16,
    # D of the paper: the descriptor dimension.
    "descriptor_dim": 8,
    # Output scales; a subset of (2, 4, 8) (the decoder levels that exist).
    "scales": (2, 4, 8),
    # Normalization after each encoder conv: "batch" (BatchNorm2d), "group" (GroupNorm with
    # groups of 4 channels, batch-size independent) or "none".
    "norm": "batch",
    # Per-pixel L2 normalization of descriptors (see the module docstring for why).
    "normalize_descriptors": True,
    # Input normalization applied inside the network: (x - mean) / std per RGB channel, with x
    # in [0, 1].
    "mean": (0.485, 0.456, 0.406),
    "std": (0.229, 0.224, 0.225),
    # Seed of the weight initialization (torch's global RNG is left untouched).
    "init_seed": 0,
}

PRECISIONS = ("float32", "bfloat16")  # the LFE's arithmetic (forward's precision)


def native_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively: on x86 AMX or AVX512-BF16 (oneDNN would also
    take plain AVX512, emulating it, slower than float32); elsewhere oneDNN's own check."""
    try:
        if platform.machine().lower() in ("x86_64", "amd64", "i686", "x86"):
            return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a torch build without these checks or without oneDNN
        return False


def resolve_precision(precision: str, device: torch.device, key: str) -> str:
    """The LFE precision a setting ``key`` stands for: "auto" is bfloat16 on a CPU with native
    bfloat16 and float32 elsewhere (a GPU included). An explicit bfloat16 on a CPU that would
    only emulate it is kept, with a warning (slower than float32); on a GPU without bfloat16 it
    is a ConfigError naming the key."""
    if precision == "auto":
        return "bfloat16" if device.type == "cpu" and native_bf16() else "float32"
    if precision not in PRECISIONS:
        raise ConfigError(f"{key}: {precision!r} is not one of {('auto',) + PRECISIONS}")
    if precision == "bfloat16":
        if device.type == "cpu" and not native_bf16():
            log.warning("%s bfloat16: this CPU has no native bfloat16 (AMX or AVX512-BF16); the LFE runs "
                        "emulated, slower than float32", key)
        elif device.type == "cuda" and not torch.cuda.is_bf16_supported():
            raise ConfigError(f"{key}: bfloat16, but the GPU {torch.cuda.get_device_name(device)} has no "
                              "bfloat16; use float32 or auto")
    return precision


class LFE(nn.Module):
    """The local feature embedding network.

    forward(image) with image (B, 3, H, W) float RGB in [0, 1], H and W divisible by 8, returns
    ``{s: (desc, heat)}`` for s in conf["scales"], with desc (B, D, H/s, W/s) (unit L2 norm per
    pixel when conf["normalize_descriptors"]) and heat (B, 1, H/s, W/s) in [0, 1].
    """

    mean: torch.Tensor  # buffers (1, 3, 1, 1): the input normalization
    std: torch.Tensor

    def __init__(self, conf: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.conf = conf = {**default_conf, **(conf or {})}
        unknown = set(conf) - set(default_conf)
        if unknown:
            raise ValueError(f"LFE conf: unknown keys {sorted(unknown)}; valid: {sorted(default_conf)}")
        if conf["norm"] not in NORMS:
            raise ValueError(f"LFE conf norm: {conf['norm']!r} is not one of {NORMS}")
        scales = tuple(int(s) for s in conf["scales"])
        if not scales or any(s not in SCALES for s in scales) or len(set(scales)) != len(scales):
            raise ValueError(f"LFE conf scales: {conf['scales']!r}; use distinct values from {SCALES}")
        if len(conf["encoder_channels"]) != 4:
            raise ValueError("LFE conf encoder_channels: expected 4 widths (stages 1..4)")
        self.scales = scales
        c1, c2, c3, c4 = (int(c) for c in conf["encoder_channels"])
        d, h, dim = int(conf["decoder_channels"]), int(conf["head_channels"]), int(conf["descriptor_dim"])
        norm = conf["norm"]

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(conf["init_seed"]))
            self.encoder = nn.ModuleList([
                nn.Sequential(conv_norm_relu(3, c1, 1, norm), conv_norm_relu(c1, c1, 1, norm)),
                encoder_stage(c1, c2, norm),
                encoder_stage(c2, c3, norm),
                encoder_stage(c3, c4, norm),
            ])
            self.top = nn.Conv2d(c4, d, 1)  # the decoder's "2D convolutional layer" on stage 4
            self.lateral = nn.ModuleDict({"4": nn.Conv2d(c3, d, 1), "2": nn.Conv2d(c2, d, 1)})
            self.desc_heads = nn.ModuleDict({str(s): head(d, h, dim) for s in scales})
            heat_heads = {str(s): head(d, h, 1) for s in scales}
            self.heat_heads = nn.ModuleDict(heat_heads)
            for m in self.modules():
                if isinstance(m, nn.Conv2d):
                    nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                    if m.bias is not None:
                        nn.init.zeros_(m.bias)
            for hh in heat_heads.values():
                out_conv = hh[-1]
                if isinstance(out_conv, nn.Conv2d) and out_conv.bias is not None:
                    nn.init.zeros_(out_conv.bias)  # heat starts near sigmoid(0) = 0.5 everywhere
        self.register_buffer("mean", torch.tensor(conf["mean"], dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(conf["std"], dtype=torch.float32).view(1, 3, 1, 1))

    def forward(self, image: torch.Tensor, with_heat: bool = True, precision: str = "float32"
                ) -> dict[int, tuple[torch.Tensor, torch.Tensor | None]]:
        """image (B, 3, H, W) in [0, 1] -> {s: (desc (B, D, H/s, W/s), heat (B, 1, H/s, W/s))}.
        with_heat=False skips the attention heads (online localization needs descriptors only;
        about 10 % of the time) and returns None in place of each heat map. precision
        "bfloat16" runs the layers under torch.autocast (fast on CPUs with AMX or AVX512-BF16)
        and the descriptor normalization and the sigmoid in float32 after it; "float32" runs
        everything in float32, also inside a caller's autocast. The maps come back float32 either
        way, and the weights stay float32."""
        if image.ndim != 4 or image.shape[1] != 3 or image.shape[2] % 8 or image.shape[3] % 8:
            raise InputError(f"LFE input: expected (B, 3, H, W) with H, W divisible by 8, got {tuple(image.shape)}")
        if precision not in PRECISIONS:
            raise InputError(f"LFE precision: {precision!r} is not one of {PRECISIONS}")
        with torch.autocast(image.device.type, torch.bfloat16, enabled=precision == "bfloat16"):
            x = (image - self.mean) / self.std
            feats = []  # encoder outputs at strides 1, 2, 4, 8
            for stage in self.encoder:
                x = stage(x)
                feats.append(x)
            levels = {8: self.top(feats[3])}
            for s, enc in ((4, feats[2]), (2, feats[1])):
                up = F.interpolate(levels[2 * s], size=enc.shape[-2:], mode="bilinear", align_corners=False)
                levels[s] = 0.5 * (up + self.lateral[str(s)](enc))  # the paper's element-wise average
            heads = {s: (self.desc_heads[str(s)](levels[s]),
                         self.heat_heads[str(s)](levels[s]) if with_heat else None) for s in self.scales}
        out = {}
        for s, (desc, heat) in heads.items():
            desc = desc.float()
            if self.conf["normalize_descriptors"]:
                # x / |x| via rsqrt of a channel sum: F.normalize's strided norm is far slower
                # on CPU for NCHW maps with few channels.
                desc = desc * torch.rsqrt((desc * desc).sum(1, keepdim=True).clamp_min(1e-12))
            out[s] = (desc, None if heat is None else torch.sigmoid(heat.float()))
        return out


    def descriptors(self, image: torch.Tensor, precision: str = "float32") -> dict[int, torch.Tensor]:
        """forward(image, with_heat=False)'s descriptor maps {s: (B, D, H/s, W/s)}, for online
        use (no gradient). On the CPU in float32 in eval mode through a frozen TorchScript graph
        of forward, traced once per input shape and weights version: freezing folds each
        batch norm into its conv and lets oneDNN fuse conv and ReLU (the same arithmetic,
        rounded differently); elsewhere, or where tracing fails, forward itself."""
        if image.device.type != "cpu" or precision != "float32" or self.training or image.ndim != 4:
            return {s: d for s, (d, _) in self(image, with_heat=False, precision=precision).items()}
        key = (tuple(image.shape), tuple(t._version for t in self.state_dict().values()))
        graphs = self.__dict__.setdefault("_graphs", {})
        if key not in graphs:
            if len(graphs) >= 4:  # a few shapes (camera counts) kept; other weights retrace
                graphs.pop(next(iter(graphs)))
            graphs[key] = self._frozen(image)
        graph = graphs[key]
        if graph is None:
            return {s: d for s, (d, _) in self(image, with_heat=False).items()}
        return dict(zip(self.scales, graph(image)))

    def _frozen(self, image: torch.Tensor) -> Any:
        """The frozen, inference-optimized trace of the descriptor maps for ``image``'s shape
        (None where TorchScript cannot trace or freeze it: forward is used then)."""
        scales = self.scales

        class Descriptors(nn.Module):
            def __init__(self, lfe: LFE) -> None:
                super().__init__()
                self.lfe = lfe

            def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
                out = self.lfe(x, with_heat=False)
                return tuple(out[s][0] for s in scales)

        try:
            with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")  # TorchScript's deprecation and tracer warnings
                example = torch.zeros(image.shape, dtype=image.dtype)
                traced = torch.jit.trace(Descriptors(self).eval(), example, check_trace=False)
                return torch.jit.optimize_for_inference(torch.jit.freeze(traced))
        except (RuntimeError, AttributeError) as err:  # a torch without TorchScript's freezing
            log.warning("LFE: no frozen graph (%s); running forward", str(err).splitlines()[0] if str(err) else err)
            return None


def conv_norm_relu(cin: int, cout: int, stride: int, norm: str) -> nn.Sequential:
    """3x3 conv (padding 1) + normalization + ReLU: one encoder layer."""
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), make_norm(norm, cout), nn.ReLU(inplace=True))


def make_norm(norm: str, channels: int) -> nn.Module:
    """The normalization layer named by conf["norm"] (Identity for "none")."""
    if norm == "batch":
        return nn.BatchNorm2d(channels)
    if norm == "group":
        return nn.GroupNorm(max(1, channels // 4), channels)
    if norm == "none":
        return nn.Identity()
    raise ValueError(f"norm {norm!r} is not one of {NORMS}")


class ResidualBlock(nn.Module):
    """Two 3x3 convs with an identity shortcut (ResNet basic block), width preserved."""

    def __init__(self, channels: int, norm: str) -> None:
        super().__init__()
        self.conv1 = conv_norm_relu(channels, channels, 1, norm)
        self.conv2 = nn.Conv2d(channels, channels, 3, 1, 1)
        self.norm2 = make_norm(norm, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, C, h, w) -> (B, C, h, w)."""
        return F.relu(x + self.norm2(self.conv2(self.conv1(x))))


def encoder_stage(cin: int, cout: int, norm: str) -> nn.Sequential:
    """Stages 2-4: a stride-2 conv and two residual blocks (5 conv layers), halving resolution."""
    return nn.Sequential(conv_norm_relu(cin, cout, 2, norm), ResidualBlock(cout, norm), ResidualBlock(cout, norm))


def head(cin: int, hidden: int, cout: int) -> nn.Sequential:
    """A head: 3x3 conv + ReLU + 1x1 conv (activation applied by the caller)."""
    return nn.Sequential(nn.Conv2d(cin, hidden, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(hidden, cout, 1))


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


@torch.inference_mode()
def measure_latency(model: LFE, height: int = 192, width: int = 384, batch: int = 1,
                    repeats: int = 20, warmup: int = 3, device: str = "cpu") -> dict[str, float]:
    """Median and best wall time (ms) of one eval-mode forward pass on a random image batch."""
    model = model.to(device).eval()
    x = torch.rand(batch, 3, height, width, generator=torch.Generator().manual_seed(0)).to(device)
    times = []
    for i in range(warmup + repeats):
        if device != "cpu":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        model(x)
        if device != "cpu":
            torch.cuda.synchronize()
        if i >= warmup:
            times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return {"median_ms": times[len(times) // 2], "best_ms": times[0]}
