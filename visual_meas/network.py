"""DA4AD network files: weights I/O, the JSON beside them, file hashes, device and tensor helpers.

One weights format: a safetensors file with the LFE (``lfe.*``) and the WFM per-cell nets
(``wfm.*``) and their confs in its metadata (:func:`save_network`, :func:`load_network`), and a
JSON beside it (same stem, :func:`sidecar_path`) with the calibration factor (and N/A limits when
chosen), the training config, the held-out split and the exact command that produced them.
Nothing is unpickled: anything but a safetensors file is refused with an InputError naming it.

Every stage (build-map, train, calibrate, evaluate, the localizer) reads and writes networks
through this module; it imports none of them.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator

from da4ad.io.config import StrictModel, validate
from da4ad.io.errors import Da4adError, InputError
from da4ad.io.outputs import Outputs, OutputSet, atomic_path, atomic_write_text

from .config import SCALES, Norm, Scale, StdLimit, WfmLevelConf
from .matching import WFM
from .model import LFE

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_WEIGHTS = "da4ad_default.safetensors"
_Channels = Annotated[int, Field(ge=1, le=4096)]
_Positive = Annotated[float, Field(gt=0.0)]


# ---- device and tensors ----------------------------------------------------------------------------

def resolve_device(device: str) -> torch.device:
    """"auto" -> cuda when available, else cpu; other names as given (InputError if unusable)."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"device {device!r}: CUDA is not available here")
    return torch.device(device)


def images_to_tensor(images: list[np.ndarray], device: torch.device | str = "cpu") -> torch.Tensor:
    """RGB uint8 images, each (H, W, 3) -> (B, 3, H, W) float32 in [0, 1]."""
    arr = np.stack([np.asarray(im) for im in images])
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
        raise InputError(f"images: expected (H, W, 3) uint8 RGB each, got {arr.shape} {arr.dtype}")
    return torch.from_numpy(arr).to(device).permute(0, 3, 1, 2).float().div_(255.0)


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ---- weights ---------------------------------------------------------------------------------------

class LfeConf(StrictModel):
    """The LFE conf a weights file carries in its metadata, validated before a network is built
    from it (:data:`~.model.default_conf` documents each key): every key required, types strict,
    sizes bounded."""

    encoder_channels: tuple[_Channels, _Channels, _Channels, _Channels]  # channels per encoder stage
    decoder_channels: _Channels
    head_channels: _Channels
    descriptor_dim: int = Field(ge=1, le=1024)  # D
    scales: list[Scale] = Field(min_length=1, max_length=len(SCALES))  # distinct
    norm: Norm
    normalize_descriptors: bool
    mean: tuple[float, float, float]  # per RGB channel, on the 0..1 scale
    std: tuple[_Positive, _Positive, _Positive]  # per RGB channel
    init_seed: int = Field(ge=0)

    @field_validator("scales")
    @classmethod
    def _distinct(cls, scales: list[int]) -> list[int]:
        if len(set(scales)) != len(scales):
            raise ValueError(f"scales must be distinct, got {scales}")
        return scales


def validated_conf(model: type[StrictModel], text: str | None, path: Path, field: str) -> dict[str, Any]:
    """The JSON text of metadata ``field`` of weights ``path`` validated by ``model``, as a dict;
    InputError naming the file and the field (and the key inside it) otherwise."""
    if text is None:
        raise InputError(f"{path}: metadata {field!r} missing (not DA4AD weights)")
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, RecursionError):
        raise InputError(f"{path}: metadata {field!r} is not valid JSON") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: metadata {field!r} must be a JSON object, got {type(data).__name__}")
    try:
        return validate(model, data, f"{path}: metadata {field}").model_dump()
    except Da4adError as err:
        raise InputError(str(err)) from None


def default_weights_path() -> Path:
    """The shipped default weights (InputError when the package carries none)."""
    path = WEIGHTS_DIR / DEFAULT_WEIGHTS
    if not path.is_file():
        raise InputError(f"{path}: the shipped DA4AD weights are missing; train them with `da4ad train`")
    return path


def sidecar_path(weights: str | Path) -> Path:
    """The JSON beside a weights file: same name, suffix .json."""
    return Path(weights).with_suffix(".json")


def read_sidecar(weights: str | Path) -> dict[str, Any]:
    """The weights' JSON (calibration, training config, command); {} when there is none."""
    path = sidecar_path(weights)
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise InputError(f"{path}: not a readable weights JSON ({err})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object")
    return data


def write_sidecar(weights: str | Path, data: dict[str, Any], outputs: Outputs | None = None) -> Path:
    """Write (replace) the weights' JSON atomically (da4ad.io.outputs), staged in ``outputs``
    (the OutputSet that also writes the weights) when given."""
    path = sidecar_path(weights)
    text = json.dumps(data, indent=2, default=_json_default)
    return atomic_write_text(path, text) if outputs is None else outputs.write_text(path.name, text)


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, (np.ndarray, tuple)):
        return list(o)
    raise TypeError(f"not JSON-serializable: {type(o).__name__}")


def save_network(path: str | Path, lfe: LFE, wfm: WFM, extra_tensors: dict[str, torch.Tensor] | None = None) -> Path:
    """Write LFE + WFM weights (and e.g. optimizer moments) as one safetensors file; the confs go
    into its metadata. Written to a temporary name and renamed."""
    from safetensors.torch import save_file

    path = Path(path)
    state = {f"lfe.{k}": v for k, v in lfe.state_dict().items()}
    state.update({f"wfm.{k}": v for k, v in wfm.state_dict().items()})
    state.update(extra_tensors or {})
    state = {k: v.detach().contiguous().cpu() for k, v in state.items()}
    meta = {"lfe_conf": json.dumps(lfe.conf, default=_json_default),
            "wfm_conf": json.dumps(wfm.conf, default=_json_default), "format": NETWORK_FORMAT}
    with atomic_path(path) as tmp:
        save_file(state, str(tmp), metadata=meta)
    return path


def write_network_files(src: Path | None, out: Path, sidecar: dict[str, Any], command: str) -> Path:
    """``src`` copied to ``out`` (None: ``out`` is kept) and the weights' JSON, committed as one
    set (da4ad.io.outputs.OutputSet): a kill or a failure never pairs new weights with an old
    JSON, and a second run writing the same weights is refused."""
    with OutputSet(out.parent, label=out.name, manifest=False, command=command or None) as outputs:
        if src is not None:
            outputs.copy(src, out.name)
        write_sidecar(out, sidecar, outputs)
    return out


def read_tensors(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """All tensors and the metadata of a safetensors file; anything else (a pickle included) is
    refused with an InputError naming the file."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: weights file not found")
    try:
        with safe_open(str(path), framework="pt") as f:
            return {k: f.get_tensor(k) for k in f.keys()}, dict(f.metadata() or {})
    except (SafetensorError, OSError, ValueError) as err:
        raise InputError(f"{path}: not a safetensors weights file ({err})") from None


NETWORK_FORMAT = "da4ad-network-1"  # the metadata "format" save_network writes


class WfmConf(StrictModel):
    """The WFM conf a weights file carries in its metadata: every key required, types strict."""

    levels: list[WfmLevelConf] = Field(min_length=1, max_length=8)
    marginalization: Literal["weighted", "reduce"]
    cell_net: Literal["conv3d", "identity"]
    cost_gain: float = Field(gt=0.0)
    min_depth_m: float = Field(ge=0.0)  # m
    detach_centres: bool
    distance_eps: float = Field(gt=0.0)
    init_seed: int = Field(ge=0)


def load_network(path: str | Path, device: torch.device | str = "cpu") -> tuple[LFE, WFM, dict[str, Any]]:
    """(LFE, WFM, sidecar JSON) in eval mode from a weights file written by :func:`save_network`.
    Every metadata field is validated first (format, :class:`LfeConf`,
    :class:`WfmConf`); every network tensor must be finite floating point. InputError naming the
    file and the field otherwise."""
    path = Path(path)
    state, meta = read_tensors(path)
    unknown = sorted(set(meta) - {"format", "lfe_conf", "wfm_conf"})
    if unknown:
        raise InputError(f"{path}: metadata {unknown[0]!r}: unknown field (DA4AD weights carry format, "
                         "lfe_conf and wfm_conf)")
    if meta.get("format") != NETWORK_FORMAT:
        got = "missing" if "format" not in meta else f"{meta['format']!r}"
        raise InputError(f"{path}: metadata 'format': expected {NETWORK_FORMAT!r}, got {got} "
                         "(not DA4AD network weights)")
    lfe_conf = validated_conf(LfeConf, meta.get("lfe_conf"), path, "lfe_conf")
    wfm_conf = validated_conf(WfmConf, meta.get("wfm_conf"), path, "wfm_conf")
    wfm_conf["levels"] = tuple(wfm_conf["levels"])
    for name, tensor in state.items():
        if name.startswith(("lfe.", "wfm.")) and tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise InputError(f"{path}: tensor {name!r} holds NaN or infinite values")
    try:
        lfe, wfm = LFE(lfe_conf), WFM(wfm_conf)
    except ValueError as err:
        raise InputError(f"{path}: metadata: {err}") from None
    for name, module in (("lfe", lfe), ("wfm", wfm)):
        sub = {k[len(name) + 1:]: v for k, v in state.items() if k.startswith(name + ".")}
        try:
            module.load_state_dict(sub)
        except RuntimeError as err:
            raise InputError(f"{path}: {name} weights do not fit its conf ({str(err).splitlines()[0]})") from None
    info = read_sidecar(path)
    check_sidecar(info, sidecar_path(path))
    return lfe.to(device).eval(), wfm.to(device).eval(), info


class SpreadEntry(StrictModel):
    """The per-frame spread model in a weights JSON (calibration.SpreadModel)."""

    slope: float
    reference: float = Field(gt=0.0)
    low: float = Field(gt=0.0)
    high: float = Field(gt=0.0)


class CalibrationEntry(BaseModel):
    """What a localizer reads of a weights JSON's "calibration" entry (the rest is a record of
    how it was fitted, not read back): checked before use."""

    model_config = ConfigDict(extra="ignore", frozen=True, allow_inf_nan=False)

    factor: float = Field(1.0, gt=0.0)
    spread: SpreadEntry | None = None
    na_max_std: list[StdLimit | None] | None = None


class _Sidecar(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)

    calibration: CalibrationEntry


def check_sidecar(info: dict[str, Any], path: Path) -> None:
    """A weights JSON's "calibration" entry is what a localizer can use (InputError naming the
    file and the key otherwise)."""
    cal = info.get("calibration")
    if cal is None:
        return
    if not isinstance(cal, dict):
        raise InputError(f"{path}: calibration must be a JSON object, got {type(cal).__name__}")
    try:
        validate(_Sidecar, {"calibration": cal}, str(path))  # errors name calibration.<key>
    except Da4adError as err:
        raise InputError(str(err)) from None
