"""LFE: structure (17 encoder convs in 4 stages), shapes, ranges, determinism, safe weights."""

import pickle
from pathlib import Path

import pytest
import torch
from torch import nn

from da4ad.io.errors import ConfigError, InputError
from da4ad.visual_meas.matching import WFM
from da4ad.visual_meas.model import LFE, count_parameters, resolve_precision
from da4ad.visual_meas.network import load_network, save_network


@pytest.fixture(scope="module")
def model() -> LFE:
    return LFE().eval()


def test_encoder_has_17_conv_layers_in_4_stages(model: LFE) -> None:
    convs = [m for m in model.encoder.modules() if isinstance(m, nn.Conv2d)]
    assert len(convs) == 17
    per_stage = [[m for m in stage.modules() if isinstance(m, nn.Conv2d)] for stage in model.encoder]
    assert [len(s) for s in per_stage] == [2, 5, 5, 5]
    assert all(c.stride == (1, 1) for c in per_stage[0])
    for stage in per_stage[1:]:  # a stride-2 conv, then two residual blocks of two 3x3 convs
        assert stage[0].stride == (2, 2)
        assert all(c.stride == (1, 1) and c.kernel_size == (3, 3) for c in stage[1:])


@pytest.mark.parametrize("hw", [(192, 384), (104, 200)])  # 104 x 200 is divisible by 8, not 16
def test_output_shapes_ranges_and_unit_descriptors(model: LFE, hw: tuple[int, int]) -> None:
    H, W = hw
    x = torch.rand(2, 3, H, W, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        out = model(x)
    assert sorted(out) == [2, 4, 8]
    for s, (desc, heat) in out.items():
        assert desc.shape == (2, 8, H // s, W // s)
        assert heat.shape == (2, 1, H // s, W // s)
        assert float(heat.min()) >= 0.0 and float(heat.max()) <= 1.0
        torch.testing.assert_close(desc.norm(dim=1), torch.ones(2, H // s, W // s), atol=1e-5, rtol=0)


def test_decoder_averages_upsampled_and_lateral_features() -> None:
    m = LFE({"scales": (4,)}).eval()
    captured = {}
    m.desc_heads["4"].register_forward_hook(lambda mod, inp, out: captured.setdefault("level4", inp[0]))
    x = torch.rand(1, 3, 64, 128, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        m(x)
        feats, h = [], (x - m.mean) / m.std
        for stage in m.encoder:
            h = stage(h)
            feats.append(h)
        up = torch.nn.functional.interpolate(m.top(feats[3]), size=feats[2].shape[-2:], mode="bilinear",
                                             align_corners=False)
        expected = (up + m.lateral["4"](feats[2])) / 2
    torch.testing.assert_close(captured["level4"], expected)


def test_same_seed_same_weights_and_parameter_count() -> None:
    a, b, c = LFE(), LFE(), LFE({"init_seed": 1})
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    assert 100_000 < count_parameters(a) < 1_000_000


def test_bfloat16_forward_returns_float32_maps_near_the_float32_ones(model: LFE) -> None:
    x = torch.rand(1, 3, 64, 128, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        ref, low = model(x), model(x, precision="bfloat16")
    assert all(p.dtype == torch.float32 for p in model.parameters())  # the weights stay float32
    for s, (desc, heat) in low.items():
        assert desc.dtype == heat.dtype == torch.float32
        # unit descriptors (normalized in float32): bfloat16 keeps about 3 significant digits
        # through 17 layers
        torch.testing.assert_close(desc.norm(dim=1), torch.ones_like(desc[:, 0]), atol=1e-5, rtol=0)
        assert float((desc - ref[s][0]).norm(dim=1).max()) < 0.05
        assert float((heat - ref[s][1]).abs().max()) < 0.1
        assert not torch.equal(desc, ref[s][0])  # it really ran in lower precision
    with pytest.raises(InputError, match="precision"):
        model(x, precision="float16")
    with torch.no_grad(), torch.autocast("cpu", torch.bfloat16):  # a caller's autocast: float32 is float32
        inner = model(x)
    assert all(torch.equal(inner[s][0], ref[s][0]) for s in ref)


def test_auto_precision_follows_the_cpu(monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    from da4ad.visual_meas import model as model_module

    cpu = torch.device("cpu")
    for native, expected in ((True, "bfloat16"), (False, "float32")):
        monkeypatch.setattr(model_module, "native_bf16", lambda native=native: native)
        assert resolve_precision("auto", cpu, "k") == expected
        assert resolve_precision("float32", cpu, "k") == "float32"
    with caplog.at_level("WARNING"):  # asked for explicitly on a CPU without it: kept, with a warning
        assert resolve_precision("bfloat16", cpu, "lfe_precision") == "bfloat16"
    assert "lfe_precision bfloat16" in caplog.text and "emulated" in caplog.text
    assert resolve_precision("auto", torch.device("cuda"), "k") == "float32"  # GPUs: float32 unless asked
    with pytest.raises(ConfigError, match="k: 'half'"):
        resolve_precision("half", cpu, "k")


def test_bad_conf_and_input() -> None:
    with pytest.raises(ValueError, match="batch"):
        LFE({"norm": "layer"})
    with pytest.raises(ValueError, match="unknown keys"):
        LFE({"channels": 3})
    with pytest.raises(ValueError, match="scales"):
        LFE({"scales": (16,)})
    with pytest.raises(InputError, match="divisible by 8"):
        LFE()(torch.rand(1, 3, 100, 200))


def test_weights_round_trip(tmp_path: Path) -> None:
    m = LFE({"norm": "group", "decoder_channels": 16}).eval()
    m2, _, _ = load_network(save_network(tmp_path / "net.safetensors", m, WFM()))
    x = torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        a, b = m(x), m2(x)
    for s in a:
        torch.testing.assert_close(a[s][0], b[s][0])


class _Payload:
    """Unpickling this would create a marker file: proves that a pickle is never executed."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_pickle_carrying_code_is_refused(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.safetensors"
    evil.write_bytes(pickle.dumps({"w": _Payload(marker)}))
    with pytest.raises(InputError, match="not a safetensors"):
        load_network(evil)
    with pytest.raises(InputError, match="not found"):
        load_network(tmp_path / "missing.safetensors")
    assert not marker.exists()
