"""Pipeline stage ``visualize``: the paper's Figure 4 (images, heatmaps, feature maps and
keypoints) on our data, one PNG per online frame.

``main(log, map_path, out_dir, frames=4, camera="front", weights=None, config=None) -> list[Path]``
picks ``frames`` camera frames of ``log`` evenly spaced in time (or the frames at given stamps),
localizes each against the map with a prior drawn like the evaluation's (ground truth composed
with a seeded uniform offset, :func:`~.evaluate.draw_prior`) and draws, per frame:

(a) the online image;
(b) the nearest map frame's image, re-read from the mapping log the map was built from (the map
    database stores no images, only the log's file name in its meta: the log is looked for
    beside the map and beside the online log, or given as ``map_log``), with the map frame's
    keypoints on it; without the log, those keypoints on a blank canvas (the title says so);
(c) the LFE attention heatmap of the online image at s = 2, 4, 8, bilinearly upsampled to the
    image (colour scale fixed to [0, 1]);
(d) the online descriptor maps (D = 8) as PCA colours, per scale (:func:`pca_colours`);
(e) the map keypoints selected by the map's keypoint selection (WFPS by default) projected into
    the online image under the ground-truth pose, coloured by their attention weight;
and the localizer's result: the offset estimate vs the truth, its calibrated standard
deviations, and the final level's marginals P(dx), P(dy), P(dyaw) as line plots.

Drawing uses matplotlib's object API on an Agg canvas (no pyplot, no global backend switch), so
it runs headless and does not disturb a host application's matplotlib state. Every figure has
the same pixel size, :data:`FIGSIZE_IN` x ``dpi``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch

from da4ad.core.se2 import planar_pose
from da4ad.io.errors import InputError
from da4ad.io.outputs import atomic_write_bytes
from da4ad.io.profile import SensorProfile
from da4ad.io.records import CameraInfo, VisualMeasurement
from da4ad.io.topics import TopicConfig

from .config import LocalizerConfig, PriorConfig
from .evaluate import draw_prior, map_cameras
from .frames import PosedFrame, ground_truth_track, posed_frames
from .geometry import project_world_points
from .localizer import Localizer
from .mapdb import MapDB, MapFrame
from .network import images_to_tensor

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.collections import PathCollection
    from matplotlib.figure import Figure

_logger = logging.getLogger(__name__)

SCALES = (2, 4, 8)
FIGSIZE_IN = (15.0, 10.0)  # inches (width, height); times dpi gives the PNG's pixel size
DEFAULT_DPI = 80
# how far after a requested stamp a camera frame may be (10 Hz cameras: one period is 0.1 s)
FRAME_WINDOW_NS = 1_000_000_000
_MARKERS = {8: ("o", 70.0), 4: ("s", 34.0), 2: ("^", 16.0)}  # scale -> (marker, size pt^2)


# ---- pure helpers ------------------------------------------------------------------------------------

def pca_colours(desc: np.ndarray, low_pct: float = 2.0, high_pct: float = 98.0) -> np.ndarray:
    """A descriptor map as colours: its first 3 principal components as R, G, B.

    desc (D, H, W) float; returns (H, W, 3) uint8. The components are those of the map's own
    pixels (centred, SVD); each component's sign is fixed so that its loading of largest
    magnitude is positive (the same map always gives the same colours). Each channel is
    normalised robustly: its ``low_pct`` .. ``high_pct`` percentiles map to 0 .. 255, clipped.
    A component without spread (fewer than 3 varying directions, or a constant map) is mid-grey
    (128).
    """
    d = np.asarray(desc, dtype=np.float64)
    if d.ndim != 3 or d.shape[0] < 1 or d.shape[1] < 1 or d.shape[2] < 1:
        raise InputError(f"pca_colours: descriptors must be (D, H, W), got shape {d.shape}")
    if not np.all(np.isfinite(d)):
        raise InputError("pca_colours: descriptors hold non-finite values")
    D, H, W = d.shape
    x = d.reshape(D, H * W).T  # (HW, D)
    x = x - x.mean(axis=0)
    # right singular vectors = principal directions; full_matrices=False keeps it (HW, D)-sized
    _, sv, vt = np.linalg.svd(x, full_matrices=False)
    k = min(3, vt.shape[0])
    comps = vt[:k]
    signs = np.sign(comps[np.arange(k), np.argmax(np.abs(comps), axis=1)])
    comps = comps * np.where(signs == 0, 1.0, signs)[:, None]
    proj = x @ comps.T  # (HW, k)
    out = np.full((H * W, 3), 128.0)
    # a direction whose singular value is at round-off level carries no structure: left grey
    tol = max(sv[0] if sv.size else 0.0, 1e-300) * 1e-9
    for c in range(k):
        if sv[c] <= tol:
            continue
        lo, hi = np.percentile(proj[:, c], [low_pct, high_pct])
        if hi - lo <= 1e-12 * max(1.0, abs(hi)):  # spread only in outliers beyond the percentiles
            lo, hi = float(proj[:, c].min()), float(proj[:, c].max())
        if hi > lo:
            out[:, c] = np.clip((proj[:, c] - lo) / (hi - lo), 0.0, 1.0) * 255.0
    return np.round(out).astype(np.uint8).reshape(H, W, 3)


def upsample(grid: np.ndarray, width: int, height: int) -> np.ndarray:
    """A scale-s map (h, w) bilinearly resized to the image (height, width), float32.

    cv2's INTER_LINEAR uses pixel centres at half-integers, the ``align_corners=False``
    convention of the LFE's feature maps (:mod:`.geometry`)."""
    g = np.asarray(grid, dtype=np.float32)
    if g.ndim != 2:
        raise InputError(f"upsample: expected an (h, w) map, got shape {g.shape}")
    return cv2.resize(g, (int(width), int(height)), interpolation=cv2.INTER_LINEAR)


def even_stamps(start_ns: int, end_ns: int, n: int) -> list[int]:
    """n stamps evenly spaced in [start_ns, end_ns): the centres of n equal slices (ns)."""
    if n < 1:
        raise InputError(f"frames: expected at least 1, got {n}")
    span = int(end_ns) - int(start_ns)
    return [int(start_ns) + int(span * (k + 0.5) / n) for k in range(n)]


def find_mapping_log(map_meta: dict, map_path: Path, log_path: Path, explicit: Path | None = None) -> Path | None:
    """The mapping log a map was built from, or None when it cannot be found.

    explicit (a path given by the user) wins; else meta ``mapping_log`` (the map stores the
    log's file name) is looked for as given, beside the map, and beside the online log."""
    if explicit is not None:
        if not explicit.is_file():
            raise InputError(f"{explicit}: mapping log not found")
        return explicit
    name = map_meta.get("mapping_log")
    if not isinstance(name, str) or not name:
        return None
    base = Path(name).name
    cands = ([Path(name)] if Path(name).is_absolute() else []) + [map_path.parent / base, log_path.parent / base]
    return next((c for c in cands if c.is_file()), None)


def keypoints_in_view(mf: MapFrame, T_world_body: np.ndarray, camera: CameraInfo, map_camera: str
                      ) -> dict[int, tuple[np.ndarray, np.ndarray, int]]:
    """Per scale, the map frame's keypoints (those its camera ``map_camera`` mapped) projected
    into ``camera`` from the body pose T_world_body (4, 4): (uv (M, 2) px of those in view,
    their attention weights (M,), the number of keypoints of that camera N >= M)."""
    names = [c.name for c in mf.cameras]
    ci = names.index(map_camera) if map_camera in names else -1
    out: dict[int, tuple[np.ndarray, np.ndarray, int]] = {}
    for s, kp in sorted(mf.keypoints.items()):
        sel = kp.camera_index == ci
        pts, w = kp.points_world[sel], kp.weights[sel]
        if len(pts) == 0:
            out[s] = (np.zeros((0, 2)), np.zeros(0), 0)
            continue
        uv, _, valid = project_world_points(pts, T_world_body, camera)
        out[s] = (uv[valid], w[valid], int(len(pts)))
    return out


# ---- one frame's data ----------------------------------------------------------------------------------

@dataclass
class FramePanels:
    """Everything one figure shows (arrays only; :func:`draw_figure` renders it).

    image (H, W, 3) uint8 online RGB; heat {s: (H, W) float32 in [0, 1]} upsampled attention;
    pca {s: (H/s, W/s, 3) uint8}; map_image (H, W, 3) uint8 or None (not found); map_source:
    the mapping log it came from ("" when none); map_frame: the nearest map frame (None when no
    frame is near the prior); map_keypoints / online_keypoints: {s: (uv, weights, total)} in the
    map image (map frame's pose) and in the online image (ground-truth pose); measurement: the
    localizer's result; truth_offset (3,) (dx, dy, dyaw) m, m, rad: the truth in the prior's body
    frame; keypoint_method: the map's selection (meta config ``keypoints``).
    """

    stamp_ns: int
    log_name: str
    t_rel_s: float
    camera: CameraInfo
    image: np.ndarray
    heat: dict[int, np.ndarray]
    pca: dict[int, np.ndarray]
    map_image: np.ndarray | None
    map_source: str
    map_frame: MapFrame | None
    map_keypoints: dict[int, tuple[np.ndarray, np.ndarray, int]]
    online_keypoints: dict[int, tuple[np.ndarray, np.ndarray, int]]
    measurement: VisualMeasurement
    truth_offset: np.ndarray
    keypoint_method: str = "wfps"
    notes: list[str] = field(default_factory=list)


def read_map_image(mapping_log: Path, camera: str, stamp_ns: int, topics: TopicConfig = TopicConfig(),
                   profile: SensorProfile | None = None) -> np.ndarray | None:
    """The mapping log's image of ``camera`` at exactly ``stamp_ns`` (the map frame's stamp), or
    None when the log has none there. ``profile``: where the sensors are in the log (None: the
    simulator's, renamed by ``topics``)."""
    pf = next(posed_frames(mapping_log, [camera], topics, start_ns=int(stamp_ns), end_ns=int(stamp_ns) + 1,
                           profile=profile, poses="mapping"), None)
    return None if pf is None else pf.images.get(camera)


def frame_panels(loc: Localizer, pf: PosedFrame, camera: str, T_prior: np.ndarray, truth_offset: np.ndarray,
                 mapping_log: Path | None, log_name: str = "", t_rel_s: float = 0.0, keypoint_method: str = "wfps",
                 topics: TopicConfig = TopicConfig(), profile: SensorProfile | None = None) -> FramePanels:
    """Localize one posed frame and gather what its figure shows.

    loc: an open Localizer; pf: the online frame (ground truth pose, image of ``camera`` with
    its CameraInfo); T_prior (4, 4) the prior T_world_body; truth_offset (3,) with
    pf.T_world_body = T_prior @ T(truth_offset); mapping_log: the map's source log or None."""
    if camera not in pf.images or camera not in pf.cameras:
        raise InputError(f"{log_name or 'log'}: frame at {pf.stamp_ns} has no image of camera {camera!r}")
    image, info = pf.images[camera], pf.cameras[camera]
    frame = [f for f in pf.camera_frames() if f.camera == camera]
    m = loc.localize(frame, T_prior)
    with torch.inference_mode():
        out = loc.lfe(images_to_tensor([image], loc.device), with_heat=True, precision=loc.lfe_precision)
    heat, pca = {}, {}
    for s in SCALES:
        if s not in out:
            continue
        desc, h = out[s]
        heat[s] = upsample(h[0, 0].float().cpu().numpy(), info.width, info.height)
        pca[s] = pca_colours(desc[0].float().cpu().numpy())
    # the map frame the localizer matched against: the same query and limits as Localizer.localize
    cfg: LocalizerConfig = loc.config
    prior3 = planar_pose(T_prior)
    found = loc.map.nearest_frames(float(T_prior[0, 3]), float(T_prior[1, 3]), k=1,
                                   max_distance_m=cfg.max_map_distance_m, yaw=float(prior3[2]),
                                   max_yaw_diff_rad=math.radians(cfg.max_map_yaw_diff_deg))
    mf = found[0] if found else None
    notes: list[str] = []
    map_image, source, map_kp, online_kp = None, "", {}, {}
    if mf is not None:
        map_cam = next((c for c in mf.cameras if c.name == camera), None)
        if map_cam is None:
            notes.append(f"map frame {mf.id} has no camera {camera!r}")
        else:
            map_kp = keypoints_in_view(mf, mf.T_world_body, map_cam, camera)
            online_kp = keypoints_in_view(mf, pf.T_world_body, info, camera)
            if mapping_log is not None:
                map_image = read_map_image(mapping_log, camera, mf.stamp_ns, topics, profile)
                if map_image is None:
                    notes.append(f"{mapping_log.name} has no {camera} image at the map frame's stamp")
                else:
                    source = mapping_log.name
    return FramePanels(int(pf.stamp_ns), log_name, float(t_rel_s), info, image, heat, pca, map_image, source, mf,
                       map_kp, online_kp, m, np.asarray(truth_offset, dtype=np.float64), keypoint_method, notes)


# ---- drawing ------------------------------------------------------------------------------------------

def _image_axes(ax: Axes, title: str) -> None:
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])


def _scatter_keypoints(ax: Axes, kps: dict[int, tuple[np.ndarray, np.ndarray, int]]) -> PathCollection | None:
    """Keypoints of every scale (marker by scale, colour by attention); returns the last
    scatter (for a colorbar) or None."""
    last = None
    for s in sorted(kps, reverse=True):  # coarse (large markers) first, fine ones on top
        uv, w, n = kps[s]
        marker, size = _MARKERS.get(s, ("o", 20.0))
        last = ax.scatter(uv[:, 0], uv[:, 1], c=w, cmap="viridis", vmin=0.0, vmax=1.0, s=size, marker=marker,
                          edgecolors="white", linewidths=0.5, label=f"s={s}: {len(uv)}/{n}")
    if kps:
        ax.legend(loc="lower left", fontsize=7, framealpha=0.7, markerscale=0.8)
    return last


def _offset_text(v: np.ndarray) -> str:
    return f"dx {v[0]:+.3f} m  dy {v[1]:+.3f} m  dyaw {math.degrees(v[2]):+.3f} deg"


def draw_figure(p: FramePanels, path: str | Path, dpi: int = DEFAULT_DPI) -> Path:
    """Render one frame's panels to a PNG of FIGSIZE_IN x dpi pixels; returns the path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure  # noqa: F811 (the runtime import of the TYPE_CHECKING name)

    path = Path(path)
    W, H = p.camera.width, p.camera.height
    extent = (-0.5, W - 0.5, H - 0.5, -0.5)  # full-resolution pixel coordinates (centre convention)
    fig = Figure(figsize=FIGSIZE_IN, dpi=dpi)
    FigureCanvasAgg(fig)
    fig.suptitle(f"DA4AD on {p.log_name}  t = +{p.t_rel_s:.1f} s (stamp {p.stamp_ns})  camera {p.camera.name}",
                 fontsize=11)
    gs = fig.add_gridspec(4, 3, height_ratios=(1.0, 1.0, 1.0, 1.0), hspace=0.3, wspace=0.06,
                          left=0.03, right=0.97, top=0.93, bottom=0.06)

    ax = fig.add_subplot(gs[0, 0])
    ax.imshow(p.image, extent=extent)
    _image_axes(ax, "(a) online image")

    ax = fig.add_subplot(gs[0, 1])
    mf = p.map_frame
    if mf is None:
        ax.imshow(np.full((H, W, 3), 235, np.uint8), extent=extent)
        _image_axes(ax, "(b) no map frame near the prior")
    else:
        where = f"map frame {mf.id}, {mf.distance_m:.1f} m from the prior"
        if p.map_image is not None:
            ax.imshow(p.map_image, extent=extent)
            title = f"(b) {where} ({p.map_source}), its keypoints"
        else:
            ax.imshow(np.full((H, W, 3), 235, np.uint8), extent=extent)
            title = f"(b) {where}: no map image (mapping log not found);\nits keypoints on a blank canvas"
        _scatter_keypoints(ax, p.map_keypoints)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        _image_axes(ax, title)

    ax = fig.add_subplot(gs[0, 2])
    ax.imshow(p.image, extent=extent, alpha=0.75)
    sc = _scatter_keypoints(ax, p.online_keypoints)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    _image_axes(ax, f"(e) map keypoints ({p.keypoint_method.upper()}) under the true pose, colour: attention")
    if sc is not None:
        fig.colorbar(sc, ax=ax, fraction=0.025, pad=0.01)

    for j, s in enumerate(SCALES):
        ax = fig.add_subplot(gs[1, j])
        if s in p.heat:
            hm = p.heat[s]
            im = ax.imshow(hm, cmap="inferno", vmin=0.0, vmax=1.0, extent=extent)
            _image_axes(ax, f"(c) attention heatmap s={s} (mean {hm.mean():.2f}, max {hm.max():.2f})")
            if j == len(SCALES) - 1:
                fig.colorbar(im, ax=ax, fraction=0.025, pad=0.01)
        else:
            ax.axis("off")
        ax = fig.add_subplot(gs[2, j])
        if s in p.pca:
            ax.imshow(p.pca[s], extent=extent, interpolation="nearest")
            _image_axes(ax, f"(d) descriptors s={s} as PCA colours ({p.pca[s].shape[1]}x{p.pca[s].shape[0]})")
        else:
            ax.axis("off")

    sub = gs[3, :].subgridspec(1, 4, width_ratios=(1.45, 1.0, 1.0, 1.0), wspace=0.28)
    _result_text(fig.add_subplot(sub[0, 0]), p)
    m, t = p.measurement, p.truth_offset
    for j, (key, label, unit, conv) in enumerate((("x", "P(dx)", "m", 1.0), ("y", "P(dy)", "m", 1.0),
                                                   ("yaw", "P(dyaw)", "deg", 180.0 / math.pi))):
        ax = fig.add_subplot(sub[0, j + 1])
        ax.set_title(f"{label}, final level", fontsize=9)
        ax.tick_params(labelsize=7)
        ax.set_xlabel(f"offset [{unit}]", fontsize=8)
        if key not in m.marginals:
            ax.text(0.5, 0.5, "no marginals (N/A before matching)", ha="center", va="center",
                    transform=ax.transAxes, fontsize=8)
            ax.set_yticks([])
            continue
        grid = np.asarray(m.marginals[f"{key}_grid"]) * conv
        prob = np.asarray(m.marginals[key])
        ax.plot(grid, prob, "-o", color="tab:blue", ms=2.5, lw=1.2)
        ax.axvline(t[j] * conv, color="tab:green", ls="--", lw=1.2, label="truth")
        ax.axvline(m.offset[j] * conv, color="tab:red", lw=1.0, label="estimate")
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0.0)
        lo, hi = min(grid.min(), t[j] * conv), max(grid.max(), t[j] * conv)
        pad = 0.05 * max(hi - lo, 1e-6)
        ax.set_xlim(lo - pad, hi + pad)
        if j == 0:
            ax.legend(fontsize=7, loc="upper left")
    write_png(fig, path)
    return path


def write_png(fig: Figure, path: Path) -> None:
    """The figure's Agg canvas as an RGB PNG at zlib level 9 (matplotlib writes RGBA at a lower
    level: larger files)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = fig.canvas
    if not isinstance(canvas, FigureCanvasAgg):
        raise TypeError(f"write_png: the figure needs an Agg canvas, it has {type(canvas).__name__}")
    canvas.draw()
    rgb = np.asarray(canvas.buffer_rgba())[..., :3]
    ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise InputError(f"{path}: OpenCV cannot encode the figure as PNG")
    atomic_write_bytes(path, png.tobytes())  # temp name, fsync, rename (da4ad.io.outputs)


def _result_text(ax: Axes, p: FramePanels) -> None:
    """The localizer's result as monospace text."""
    m, t = p.measurement, p.truth_offset
    ax.axis("off")
    lines = [f"localizer: {'available' if m.available else 'N/A'}"]
    if not m.available:
        reason = m.reason if len(m.reason) <= 70 else m.reason[:67] + "..."
        lines.append(f"  {reason}")
    lines.append("truth    " + _offset_text(t))
    if m.available or m.marginals:
        e = m.offset - t
        e[2] = (e[2] + math.pi) % (2 * math.pi) - math.pi
        lines.append("estimate " + _offset_text(m.offset))
        lines.append("error    " + _offset_text(e))
        if np.all(np.isfinite(m.covariance)):
            sd = np.sqrt(np.maximum(np.diag(m.covariance), 0.0))
            lines.append("std      " + _offset_text(sd).replace("+", " "))
    if p.map_frame is not None:
        kp = ", ".join(f"s={s}: {len(v[0])}/{v[2]}" for s, v in sorted(p.online_keypoints.items()))
        lines.append(f"map frame {p.map_frame.id} at {p.map_frame.distance_m:.1f} m; in view {kp}")
    tm = m.timings
    if "lfe_ms" in tm:
        lines.append(f"LFE {tm['lfe_ms']:.0f} ms, matching {tm.get('match_ms', float('nan')):.0f} ms, "
                     f"total {tm.get('total_ms', float('nan')):.0f} ms")
    lines += p.notes
    ax.text(0.0, 1.0, "\n".join(lines), ha="left", va="top", family="monospace", fontsize=8,
            transform=ax.transAxes)


# ---- the stage ------------------------------------------------------------------------------------------

def online_frame(log: Path, camera: str, stamp_ns: int, topics: TopicConfig = TopicConfig(),
                 profile: SensorProfile | None = None) -> PosedFrame:
    """The first camera frame of ``log`` at or after stamp_ns (within FRAME_WINDOW_NS), posed by
    the profile's truth_pose."""
    pf = next(posed_frames(log, [camera], topics, start_ns=int(stamp_ns), end_ns=int(stamp_ns) + FRAME_WINDOW_NS,
                           profile=profile, poses="truth"), None)
    if pf is None:
        raise InputError(f"{log}: no {camera} camera frame with ground truth within "
                         f"{FRAME_WINDOW_NS / 1e9:g} s after stamp {int(stamp_ns)}")
    return pf


def main(log: str | Path, map_path: str | Path, out_dir: str | Path, frames: int = 4, camera: str = "front",
         weights: str | Path | None = None, config: LocalizerConfig | dict | str | Path | None = None,
         stamps: Sequence[int] | None = None, map_log: str | Path | None = None, seed: int = 0,
         dpi: int = DEFAULT_DPI, topics: TopicConfig = TopicConfig(),
         profile: SensorProfile | None = None) -> list[Path]:
    """Write one Figure-4 PNG per selected online frame of ``log`` into ``out_dir``.

    frames: how many, evenly spaced in time over the log's ground truth (ignored with
    ``stamps``: int ns stamps, each giving the first frame at or after it); camera: the online
    and map camera; weights / config: the Localizer's (default: the shipped weights and the
    packaged localizer.yaml); map_log: the mapping log for panel (b) (default: found from the
    map's meta); seed: the priors' offsets (uniform +-1 m, +-1 deg, as in ``evaluate``); dpi:
    the PNGs are FIGSIZE_IN x dpi pixels; profile: where the sensors and poses are in both logs
    (None: the simulator's, renamed by ``topics``). Returns the PNG paths, in time order."""
    log, map_path, out_dir = Path(log), Path(map_path), Path(out_dir)
    if not log.is_file():
        raise InputError(f"{log}: online log not found")
    if dpi < 20:
        raise InputError(f"dpi: expected at least 20, got {dpi}")
    cams = map_cameras(map_path)  # MapError when the file is not a DA4AD map
    if camera not in cams:
        raise InputError(f"{map_path}: the map has no camera {camera!r} (it holds {cams})")
    with MapDB.open(map_path) as db:
        meta = db.meta
    source = find_mapping_log(meta, map_path, log, Path(map_log) if map_log is not None else None)
    if source is None:
        _logger.warning("%s: its mapping log %r is not beside the map or the online log: panel (b) shows "
                        "the map keypoints on a blank canvas (give map_log / --map-log)", map_path,
                        meta.get("mapping_log"))
    method = str(meta.get("config", {}).get("keypoints", "wfps"))
    track = ground_truth_track(log, topics, profile=profile)
    if stamps is not None:
        targets = sorted(int(s) for s in stamps)
        if not targets:
            raise InputError("stamps: expected at least one stamp")
    else:
        targets = even_stamps(track.start_ns, track.end_ns, int(frames))
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    with Localizer(map_path, weights, config) as loc:
        for target in targets:
            pf = online_frame(log, camera, target, topics, profile)
            rng = np.random.default_rng([int(seed), int(pf.stamp_ns)])
            T_prior, d = draw_prior(pf.T_world_body, rng, PriorConfig())
            panels = frame_panels(loc, pf, camera, T_prior, d, source, log.name,
                                  (pf.stamp_ns - track.start_ns) / 1e9, method, topics, profile)
            path = draw_figure(panels, out_dir / f"figure4_{log.stem}_{camera}_{pf.stamp_ns}.png", dpi)
            written.append(path)
            m = panels.measurement
            _logger.info("%s: %s", path.name, "available" if m.available else f"N/A ({m.reason})")
    return written
