"""Crafted weights files: every metadata field of a safetensors file is validated before a
network is built from it; a missing key, a wrong type or an out-of-range size is a one-line
InputError naming the file and the field, never a KeyError or a huge allocation."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from da4ad.io.errors import InputError
from da4ad.visual_meas.matching import WFM
from da4ad.visual_meas.model import LFE
from da4ad.visual_meas.network import load_network, save_network


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    path = save_network(tmp_path_factory.mktemp("w") / "good.safetensors", LFE(), WFM())
    with safe_open(str(path), framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, dict(f.metadata())


def crafted(tmp_path: Path, good, edit_meta=None, edit_state=None) -> Path:
    state, meta = dict(good[0]), dict(good[1])
    meta = {k: json.loads(v) if k.endswith("_conf") else v for k, v in meta.items()}
    if edit_meta:
        edit_meta(meta)
    if edit_state:
        edit_state(state)
    path = tmp_path / "crafted.safetensors"
    save_file(state, str(path), metadata={k: v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()})
    return path


def one_line_input_error(fn, *args) -> str:
    with pytest.raises(InputError) as info:
        fn(*args)
    msg = str(info.value)
    assert "\n" not in msg, msg
    return msg


def test_untouched_weights_load(tmp_path, good):
    lfe, wfm, _ = load_network(crafted(tmp_path, good))
    assert lfe.conf["descriptor_dim"] == 8 and len(wfm.levels) == 3


def _del(key: str, sub: str | None = None):
    def edit(meta: dict) -> None:
        del (meta[sub] if sub else meta)[key]
    return edit


def _set(sub: str, value, *keys):
    def edit(meta: dict) -> None:
        node = meta[sub]
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value
    return edit


@pytest.mark.parametrize("edit, field", [
    (_del("lfe_conf"), "metadata 'lfe_conf' missing"),
    (_del("wfm_conf"), "metadata 'wfm_conf' missing"),
    (_del("format"), "metadata 'format': expected 'da4ad-network-1', got missing"),
    (lambda m: m.update(format="pt"), "metadata 'format': expected 'da4ad-network-1', got 'pt'"),
    (lambda m: m.update(extra="x"), "metadata 'extra': unknown field"),
    (lambda m: m.update(lfe_conf="{not json"), "metadata 'lfe_conf' is not valid JSON"),
    (lambda m: m.update(wfm_conf=[1, 2]), "metadata 'wfm_conf' must be a JSON object, got list"),
    (_del("descriptor_dim", "lfe_conf"), "metadata lfe_conf: descriptor_dim: Field required"),
    (_del("levels", "wfm_conf"), "metadata wfm_conf: levels: Field required"),
    (_set("lfe_conf", "8", "descriptor_dim"), "metadata lfe_conf: descriptor_dim: Input should be a valid integer"),
    (_set("lfe_conf", 8.5, "descriptor_dim"), "metadata lfe_conf: descriptor_dim: Input should be a valid integer"),
    (_set("lfe_conf", -1, "descriptor_dim"), "metadata lfe_conf: descriptor_dim: Input should be greater than or equal to 1"),
    (_set("lfe_conf", [8, 16, 32, 10**9], "encoder_channels"), "metadata lfe_conf: encoder_channels.3: Input should be less than or equal to 4096"),
    (_set("lfe_conf", [8, 16, 32], "encoder_channels"), "metadata lfe_conf: encoder_channels.3: Field required"),
    (_set("lfe_conf", [2, 2], "scales"), "metadata lfe_conf: scales: Value error, scales must be distinct"),
    (_set("lfe_conf", [3], "scales"), "metadata lfe_conf: scales.0: Input should be 2, 4 or 8"),
    (_set("lfe_conf", "layer", "norm"), "metadata lfe_conf: norm: Input should be 'batch', 'group' or 'none'"),
    (_set("lfe_conf", [0.2, 0.0, 0.2], "std"), "metadata lfe_conf: std.1: Input should be greater than 0"),
    (_set("lfe_conf", "yes", "normalize_descriptors"), "metadata lfe_conf: normalize_descriptors: Input should be a valid boolean"),
    (_set("wfm_conf", [], "levels"), "metadata wfm_conf: levels: List should have at least 1 item"),
    (_set("wfm_conf", 100000, "levels", 0, "n_x"), "metadata wfm_conf: levels.0.n_x: Input should be less than or equal to 64"),
    (_set("wfm_conf", 1, "levels", 1, "n_yaw"), "metadata wfm_conf: levels.1.n_yaw: Input should be greater than or equal to 2"),
    (_set("wfm_conf", -2.0, "levels", 2, "range_x_m"), "metadata wfm_conf: levels.2.range_x_m: Input should be greater than 0"),
    (_set("wfm_conf", "soft", "marginalization"), "metadata wfm_conf: marginalization: Input should be 'weighted' or 'reduce'"),
    (_set("wfm_conf", None, "cost_gain"), "metadata wfm_conf: cost_gain: Input should be a valid number"),
    (_set("wfm_conf", 1, "levels", 0, "extra"), "metadata wfm_conf: levels.0.extra: unknown key"),
])
def test_crafted_metadata_is_one_line_naming_file_and_field(tmp_path, good, edit, field):
    path = crafted(tmp_path, good, edit_meta=edit)
    msg = one_line_input_error(load_network, path)
    assert msg.startswith(f"{path}: ") and field in msg, msg


def test_non_finite_tensor_and_shape_mismatch(tmp_path, good):
    def nan(state: dict) -> None:
        name = next(k for k in state if k.startswith("lfe.") and state[k].is_floating_point())
        state[name] = torch.full_like(state[name], float("nan"))
    assert "holds NaN or infinite values" in one_line_input_error(load_network, crafted(tmp_path, good, edit_state=nan))
    # a conf that no longer fits the tensors (a valid conf, other widths)
    path = crafted(tmp_path, good, edit_meta=_set("lfe_conf", 16, "decoder_channels"))
    assert "lfe weights do not fit its conf" in one_line_input_error(load_network, path)


def test_weights_are_never_unpickled(tmp_path):
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (Path.touch, (marker,))

    evil = tmp_path / "evil.safetensors"
    evil.write_bytes(pickle.dumps({"lfe.w": Payload()}))
    assert "not a safetensors weights file" in one_line_input_error(load_network, evil)
    torch.save({"lfe.w": torch.zeros(1)}, tmp_path / "torch.safetensors")  # a torch (zip+pickle) file
    assert "not a safetensors weights file" in one_line_input_error(load_network, tmp_path / "torch.safetensors")
    assert not marker.exists()


@pytest.mark.parametrize("calibration, field", [
    (5, "calibration must be a JSON object, got int"),
    ({"factor": -1.0}, "calibration.factor: Input should be greater than 0"),
    ({"factor": "2"}, "calibration.factor: Input should be a valid number"),
    ({"spread": {"reference": 1.0, "low": 0.5, "high": 2.0}}, "calibration.spread.slope: Field required"),
    ({"spread": {"slope": 1.0, "reference": 0.0, "low": 0.5, "high": 2.0}}, "calibration.spread.reference: Input should be greater than 0"),
    ({"na_max_std": [{"x_m": "wide"}]}, "calibration.na_max_std.0.x_m: Input should be a valid number"),
])
def test_crafted_weights_json_names_the_file_and_key(tmp_path, good, calibration, field):
    """The JSON beside the weights: what the localizer reads of it (factor, spread model, N/A
    limits) is checked when the weights load."""
    path = crafted(tmp_path, good)
    json_path = path.with_suffix(".json")
    json_path.write_text(json.dumps({"calibration": calibration, "command": "da4ad train ..."}))
    msg = one_line_input_error(load_network, path)
    assert msg.startswith(f"{json_path}: ") and field in msg, msg


def test_weights_json_with_a_full_calibration_record_loads(tmp_path, good):
    path = crafted(tmp_path, good)
    path.with_suffix(".json").write_text(json.dumps({"calibration": {
        "factor": 0.5, "spread": {"slope": 0.8, "reference": 0.01, "low": 0.2, "high": 5.0},
        "na_max_std": [{"x_m": 0.8, "y_m": 0.6, "yaw_deg": 1.1}, None], "method": "nees", "samples": 40}}))
    assert load_network(path)[2]["calibration"]["factor"] == 0.5
