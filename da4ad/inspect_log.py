"""``da4ad profile``: inspect a log and write a best-guess sensor profile (io/profile.py).

:func:`inspect_log` reads a log's summary (schemas, counts, rates) and decodes the first few
messages of every ROS 2 topic with rosbags' typestore (inspection only: frame ids, header stamps
against log times, image encodings and sizes, CameraInfo distortion models, NavSatFix covariance
types and status, PointCloud2 fields) and the ``/tf_static`` and ``/tf`` trees. :func:`guess_profile`
turns that into a profile, with a comment on each choice and a note on what it could not decide;
:func:`main` writes it atomically after checking that it loads back and passes
``SensorProfile.check_against`` on the log.
"""

from __future__ import annotations

import json
import re
import statistics
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Any

from da4ad.io.errors import InputError
from da4ad.io.outputs import AtomicFile
from da4ad.io.profile import (CAMERA_INFO_SCHEMAS, GNSS_SCHEMAS, IMAGE_SCHEMAS, IMU_SCHEMAS,
                              LIDAR_SCHEMAS, POSE_SCHEMAS, TF_SCHEMAS, SensorProfile, load_profile,
                              normalize_schema)
from da4ad.io.geodesy import DATUM_METADATA
from da4ad.io.reader import LogReader

SAMPLES = 20  # messages decoded per topic
IMAGE_SAMPLES = 3  # images are large: fewer
TF_SAMPLES = 400  # /tf messages read for the dynamic tree
CLOCK_MISMATCH_S = 1.0  # s: header stamps this far from the log times (or zero) mean "log time"
# Name parts of a pose topic that mark a reference (mapping) pose source, and those that mark truth.
REFERENCE_WORDS = ("reference", "ground_truth", "groundtruth", "truth", "novatel", "ins", "applanix",
                   "oxts", "gt", "rtk", "slam")
TRUTH_WORDS = ("ground_truth", "groundtruth", "truth", "gt")
# Trailing parts of an image topic that are not the camera's name.
IMAGE_SUFFIXES = {"image", "image_raw", "image_rect", "image_color", "image_rect_color", "image_mono",
                  "compressed", "raw", "debayered", "camera_info", "image_compressed"}
GENERIC_CAMERA_PARTS = {"camera", "cameras", "cam", "image", "sensing", "sensors", "sensor"}


@dataclass
class TopicReport:
    """What the summary and the first messages of one topic say."""

    topic: str
    schema: str  # normalized (pkg/msg/Type)
    encoding: str  # message encoding
    count: int
    rate_hz: float
    frame_ids: Counter[str] = field(default_factory=Counter)
    details: dict[str, Counter[str]] = field(default_factory=dict)  # e.g. "encoding" -> {"bgr8": 3}
    stamp_offsets_s: list[float] = field(default_factory=list)  # header stamp - log time, s
    zero_stamps: int = 0
    problem: str = ""  # why its messages could not be inspected

    def detail(self, key: str) -> str | None:
        """The most common value of a detail, or None."""
        values = self.details.get(key)
        return values.most_common(1)[0][0] if values else None

    def frame_id(self) -> str | None:
        return self.frame_ids.most_common(1)[0][0] if self.frame_ids else None

    def add(self, key: str, value: object) -> None:
        self.details.setdefault(key, Counter())[str(value)] += 1


@dataclass
class LogInspection:
    path: Path
    duration_s: float
    topics: dict[str, TopicReport]
    static_edges: list[tuple[str, str]]  # (parent, child) from /tf_static
    dynamic_edges: list[tuple[str, str]]  # (parent, child) from /tf
    has_datum: bool = False  # the log's metadata holds a datum (da4ad.datum: the map frame's origin)

    def of(self, schemas: frozenset[str]) -> list[TopicReport]:
        return [r for r in self.topics.values() if r.schema in schemas]

    def frames(self) -> set[str]:
        return {f for e in self.static_edges + self.dynamic_edges for f in e}


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _inspect_message(rep: TopicReport, msg: Any, log_time: int,
                     static: dict[tuple[str, str], None], dynamic: dict[tuple[str, str], None],
                     is_static: bool) -> None:
    """Fill ``rep`` (and the tf edges) from one decoded message."""
    header = getattr(msg, "header", None)
    if header is not None:
        rep.frame_ids[header.frame_id] += 1
        stamp = _stamp_ns(header)
        rep.zero_stamps += stamp == 0
        rep.stamp_offsets_s.append((stamp - log_time) / 1e9)
    s = rep.schema
    if s == "sensor_msgs/msg/Image":
        rep.add("encoding", msg.encoding)
        rep.add("size", f"{msg.width}x{msg.height}")
    elif s == "sensor_msgs/msg/CompressedImage":
        rep.add("format", msg.format or "?")
        if "size" not in rep.details:
            import cv2
            import numpy as np

            image = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
            rep.add("size", "undecodable" if image is None else f"{image.shape[1]}x{image.shape[0]}")
    elif s == "sensor_msgs/msg/CameraInfo":
        rep.add("distortion_model", msg.distortion_model or "(empty)")
        rep.add("distortion", len(msg.d))
        rep.add("size", f"{msg.width}x{msg.height}")
    elif s == "sensor_msgs/msg/NavSatFix":
        rep.add("covariance_type", int(msg.position_covariance_type))
        rep.add("status", int(msg.status.status))
    elif s == "sensor_msgs/msg/PointCloud2":
        fields = ",".join(f"{f.name}:{f.datatype}" for f in msg.fields)
        rep.add("fields", fields)
        rep.add("organized", msg.height > 1)
    elif s == "nav_msgs/msg/Odometry":
        rep.add("child_frame", msg.child_frame_id)
    elif s == "tf2_msgs/msg/TFMessage":
        for t in msg.transforms:
            (static if is_static else dynamic)[(t.header.frame_id, t.child_frame_id)] = None
            rep.frame_ids[t.header.frame_id] += 1
            stamp = _stamp_ns(t.header)
            rep.zero_stamps += stamp == 0
            rep.stamp_offsets_s.append((stamp - log_time) / 1e9)


POINTFIELD_TYPES = {1: "int8", 2: "uint8", 3: "int16", 4: "uint16", 5: "int32", 6: "uint32",
                    7: "float32", 8: "float64"}


def inspect_log(log_path: str | Path, recover: bool = False) -> LogInspection:
    """Summary and first messages of every topic of a log (see the module docstring)."""
    path = Path(log_path)
    reader = LogReader(path, recover=recover)
    info = reader.summary()
    channels = reader.channels()
    store = _typestore()
    static: dict[tuple[str, str], None] = {}
    dynamic: dict[tuple[str, str], None] = {}
    topics: dict[str, TopicReport] = {}
    for topic, (schema, encoding) in sorted(channels.items()):
        ti = info.topics.get(topic)
        rep = TopicReport(topic, normalize_schema(schema), encoding, ti.message_count if ti else 0,
                          ti.rate_hz if ti else 0.0)
        topics[topic] = rep
        if encoding != "cdr":
            rep.problem = f"{encoding or 'no'} message encoding: not inspected"
            continue
        if rep.schema not in store.types:
            rep.problem = f"type {rep.schema} unknown to the ROS 2 typestore: not inspected"
            continue
        is_tf = rep.schema in TF_SCHEMAS
        n = TF_SAMPLES if is_tf else IMAGE_SAMPLES if rep.schema in IMAGE_SCHEMAS else SAMPLES
        messages: Iterator[tuple[int, str, bytes]] = islice(reader.raw_messages(topic), n)
        try:
            for log_time, _schema, data in messages:
                _inspect_message(rep, store.deserialize_cdr(data, rep.schema), log_time, static, dynamic,
                                 is_static="static" in topic)
        except Exception as err:  # untrusted bytes: a message rosbags cannot take apart
            rep.problem = f"a message does not decode as {rep.schema} ({type(err).__name__}: {err})"
    duration = (info.end_ns - info.start_ns) / 1e9 if info.start_ns is not None and info.end_ns is not None else 0.0
    return LogInspection(path, duration, topics, list(static), list(dynamic),
                         DATUM_METADATA in reader.metadata())


# -- the guess


@dataclass
class Guess:
    """A profile as YAML-shaped data, a comment per dotted key, and notes for the file's top."""

    data: dict[str, Any]
    comments: dict[str, str]
    notes: list[str]


def _words(topic: str) -> set[str]:
    low = topic.lower()
    parts = set(re.split(r"[^a-z0-9]+", low)) - {""}
    return parts | {w for w in ("ground_truth",) if w in low}


def _rate(rep: TopicReport) -> str:
    return f"{rep.rate_hz:.3g} Hz" if rep.rate_hz > 0 else "one message" if rep.count == 1 else "rate unknown"


def _pick(reps: list[TopicReport], prefer: tuple[str, ...] = ()) -> tuple[TopicReport | None, str]:
    """The best of several topics of one kind (preferred name parts, then rate), and why."""
    if not reps:
        return None, ""
    scored = sorted(reps, key=lambda r: (-len(_words(r.topic) & set(prefer)), -r.rate_hz, r.topic))
    best = scored[0]
    if len(reps) == 1:
        return best, ""
    others = ", ".join(r.topic for r in scored[1:])
    why = "its name" if _words(best.topic) & set(prefer) else "the highest rate"
    return best, f"chosen by {why} over {others}"


def _camera_namespace(topic: str) -> str:
    parts = [p for p in topic.split("/") if p]
    while len(parts) > 1 and parts[-1].lower() in IMAGE_SUFFIXES:
        parts.pop()
    return "/" + "/".join(parts)


def _camera_name(namespace: str, frame_id: str | None) -> str:
    parts = [p for p in namespace.split("/") if p]
    for part in reversed(parts):
        if part.lower() not in GENERIC_CAMERA_PARTS:
            return part
    if frame_id:
        name = re.sub(r"^camera_", "", frame_id)
        return re.sub(r"(_optical_frame|_optical|_frame|_link)$", "", name) or frame_id
    return parts[-1] if parts else "camera"


def _cameras(ins: LogInspection, comments: dict[str, str], notes: list[str]) -> list[dict[str, Any]]:
    images = ins.of(IMAGE_SCHEMAS)
    infos = ins.of(CAMERA_INFO_SCHEMAS)
    by_ns: dict[str, list[TopicReport]] = {}
    for rep in images:
        by_ns.setdefault(_camera_namespace(rep.topic), []).append(rep)
    cams: list[dict[str, Any]] = []
    used: set[str] = set()
    for ns, reps in sorted(by_ns.items()):
        # one stream per camera: raw Image (lossless) before CompressedImage
        reps.sort(key=lambda r: (r.schema != "sensor_msgs/msg/Image", r.topic))
        img = reps[0]
        frame = img.frame_id()
        info = next((r for r in infos if _camera_namespace(r.topic) == ns), None) or \
            next((r for r in infos if frame and r.frame_id() == frame), None)
        name = _camera_name(ns, frame)
        while name in used:
            name += "_2"
        used.add(name)
        i = len(cams)
        what = (f"{img.schema.split('/')[-1]} {img.detail('encoding') or img.detail('format') or ''} "
                f"{img.detail('size') or ''}, {_rate(img)}").replace("  ", " ")
        comments[f"cameras.{i}.image_topic"] = what + (
            f"; also here: {', '.join(r.topic for r in reps[1:])}" if len(reps) > 1 else "")
        if info is None:
            notes.append(f"image topic {img.topic} has no CameraInfo (none in its namespace or frame): "
                         "left out; add it to cameras with intrinsics to use it")
            continue
        model = info.detail("distortion_model")
        comments[f"cameras.{i}.camera_info_topic"] = f"distortion {model}, {info.detail('size')}"
        if info.frame_id() and frame and info.frame_id() != frame:
            notes.append(f"camera {name}: the images' frame {frame} differs from the CameraInfo's "
                         f"{info.frame_id()}; the images' frame is used")
        if frame and frame not in ins.frames():
            notes.append(f"camera {name}: frame {frame} is not in the tf trees: give cameras.{i}.extrinsics")
        comments[f"cameras.{i}.frame_id"] = "the images' header frame_id" + (
            "" if frame in ins.frames() else " (not in tf!)")
        comments[f"cameras.{i}.latency_s"] = "unknown from the log: null = none (the stamps taken as exposure times)"
        cams.append({"name": name, "image_topic": img.topic, "camera_info_topic": info.topic,
                     "frame_id": frame, "intrinsics": None, "extrinsics": None, "latency_s": None})
    for info in infos:
        if not any(c["camera_info_topic"] == info.topic for c in cams):
            notes.append(f"CameraInfo topic {info.topic} matched no image topic")
    return cams


def _tf_root(edges: list[tuple[str, str]], child: str) -> str | None:
    """The top of the chain above ``child`` in ``edges``."""
    parents = {c: p for p, c in edges}
    top, seen = None, set()
    while child in parents and child not in seen:
        seen.add(child)
        top = child = parents[child]
    return top


def _pose_source(rep: TopicReport, body: str) -> dict[str, Any]:
    kind = next(k for k, schemas in POSE_SCHEMAS.items() if rep.schema in schemas)
    child = rep.detail("child_frame") if kind == "odometry" else None
    return {"kind": kind, "topic": rep.topic, "parent_frame": rep.frame_id() or "map",
            "child_frame": child or body, "required": False}


def guess_profile(ins: LogInspection) -> Guess:
    """A profile for the inspected log (see the module docstring)."""
    c: dict[str, str] = {}
    notes: list[str] = []
    data: dict[str, Any] = {}

    # pose sources first: the body frame is what they pose
    poses = [r for r in ins.topics.values() if any(r.schema in s for k, s in POSE_SCHEMAS.items() if k != "tf")]
    order = {"nav_msgs/msg/Odometry": 0, "geometry_msgs/msg/PoseWithCovarianceStamped": 1}
    poses.sort(key=lambda r: (-len(_words(r.topic) & set(REFERENCE_WORDS)), order.get(r.schema, 2),
                              -r.rate_hz, r.topic))
    mapping = poses[0] if poses else None
    frames = ins.frames()
    pose_child = mapping.detail("child_frame") if mapping is not None else None
    roots = Counter(p for p, _ in ins.static_edges)
    if pose_child and (pose_child in frames or not frames):
        body, why = pose_child, f"the frame {mapping.topic if mapping else ''} poses"
    elif "base_link" in frames:
        body, why = "base_link", "named so in tf"
    elif roots:
        body, why = roots.most_common(1)[0][0], "the frame most static transforms hang from"
    else:
        body, why = pose_child or "base_link", "no tf to tell: the default"
    data["body_frame"] = body
    c["body_frame"] = why

    sensors = [r for r in ins.topics.values() if r.schema in IMU_SCHEMAS | GNSS_SCHEMAS | IMAGE_SCHEMAS
               | LIDAR_SCHEMAS and r.stamp_offsets_s]
    bad = [r.topic for r in sensors if r.zero_stamps or
           abs(statistics.median(r.stamp_offsets_s)) > CLOCK_MISMATCH_S]
    data["time_source"] = "log" if bad else "header"
    c["time_source"] = (f"header stamps zero or more than {CLOCK_MISMATCH_S:g} s from the log times on "
                        f"{', '.join(bad)}" if bad else "the header stamps agree with the log times")
    tf_static = "/tf_static" if "/tf_static" in ins.topics else next(
        (r.topic for r in ins.of(TF_SCHEMAS) if "static" in r.topic), None)
    data["tf_static_topic"] = tf_static
    c["tf_static_topic"] = ("static transforms: "
                            + ", ".join(f"{p}->{ch}" for p, ch in ins.static_edges[:12])
                            + (" ..." if len(ins.static_edges) > 12 else "")) if tf_static else \
        "no static transforms in the log: give every extrinsics override"
    data["tf_topic"] = "/tf"
    c["tf_topic"] = ("dynamic transforms: " + ", ".join(
        f"{p}->{ch}" for p, ch in ins.dynamic_edges[:12])) if "/tf" in ins.topics else \
        "not in this log (no dynamic transforms); logs that have it are read"

    imu, why = _pick(ins.of(IMU_SCHEMAS), ("imu", "data"))
    data["imu"] = {"topic": imu.topic if imu else None, "required": imu is not None,
                   "frame_id": imu.frame_id() if imu else None, "extrinsics": None, "noise": None}
    c["imu.topic"] = f"{_rate(imu)}; {why}".rstrip("; ") if imu else "no sensor_msgs/msg/Imu topic in the log"
    if imu is not None:
        f = imu.frame_id()
        c["imu.frame_id"] = "the messages' frame_id" + ("" if f in frames or f == body else
                                                        " (not in tf: give imu.extrinsics)")
        if f not in frames and f != body:
            notes.append(f"IMU frame {f} is not in the tf trees: its mounting is unknown (imu.extrinsics)")

    gnss, why = _pick(ins.of(GNSS_SCHEMAS), ("fix", "gnss", "gps"))
    antenna = gnss.frame_id() if gnss is not None else None
    data["gnss"] = {"topic": gnss.topic if gnss else None, "required": gnss is not None,
                    "antenna_frame": antenna if antenna in frames else None, "lever_arm_m": None,
                    "unknown_covariance_sigma_m": None, "noise": None, "datum": None}
    if gnss is not None:
        if ins.has_datum:
            c["gnss.datum"] = "null: the log's datum metadata places the fixes"
        else:
            c["gnss.datum"] = ("no datum in the log: null takes the map's (build-map estimates it from the "
                               "mapping poses); or {latitude: deg, longitude: deg, altitude: m} of the map "
                               "frame's origin")
            notes.append("GNSS needs a datum: from the map (build-map estimates it from the reference poses) "
                         "or set gnss.datum")
        cov = gnss.details.get("covariance_type", Counter())
        status = gnss.details.get("status", Counter())
        c["gnss.topic"] = (f"{_rate(gnss)}; covariance types {dict(cov)}, status {dict(status)}"
                           + (f"; {why}" if why else ""))
        c["gnss.antenna_frame"] = (f"{antenna}: in tf (lever arm from tf)" if antenna in frames else
                                   f"the fixes' frame {antenna or '(empty)'} is not in tf: lever arm from "
                                   "lever_arm_m or the fusion config")
        if "0" in cov:
            c["gnss.unknown_covariance_sigma_m"] = ("fixes here have covariance type 0 (unknown): null takes the "
                                                    "fusion config's gnss.unknown_covariance_sigma; set [e, n, u] m "
                                                    "for this receiver")
    else:
        c["gnss.topic"] = "no sensor_msgs/msg/NavSatFix topic in the log"

    lidar, why = _pick(ins.of(LIDAR_SCHEMAS), ("points", "lidar", "top", "velodyne", "concatenated"))
    data["lidar"] = {"topic": lidar.topic if lidar else None, "required": False,
                     "frame_id": lidar.frame_id() if lidar else None, "extrinsics": None}
    c["lidar.topic"] = (f"{_rate(lidar)}, fields {_fields(lidar)}" + (f"; {why}" if why else "")) if lidar \
        else "no sensor_msgs/msg/PointCloud2 topic in this log (build-map needs one)"
    c["lidar.required"] = "only build-map reads it; online drives often lack it"

    data["cameras"] = _cameras(ins, c, notes) or None
    if data["cameras"] is None:
        c["cameras"] = "no camera with a CameraInfo (replay without --map only)"

    truth = next((r for r in poses if _words(r.topic) & set(TRUTH_WORDS)), None)
    if mapping is not None:
        data["mapping_pose"] = _pose_source(mapping, body)
        c["mapping_pose"] = f"{mapping.schema} {mapping.topic}, {_rate(mapping)}"
        if len(poses) > 1:
            named = bool(_words(mapping.topic) & set(REFERENCE_WORDS))
            notes.append(f"{len(poses)} pose topics ({', '.join(r.topic for r in poses)}): mapping_pose is "
                         f"{mapping.topic} by {'its name' if named else 'its type and rate'}; check it is the reference")
    else:
        chain_root = _tf_root(ins.dynamic_edges, body)
        if chain_root is not None:
            data["mapping_pose"] = {"kind": "tf", "topic": None, "parent_frame": chain_root,
                                    "child_frame": body, "required": False}
            c["mapping_pose"] = f"no pose topic: the /tf chain {chain_root} -> {body}"
        else:
            data["mapping_pose"] = None
            c["mapping_pose"] = "no pose topic and no /tf chain to the body: this log cannot build a map"
            notes.append("no pose source found: mapping_pose and truth_pose are null")
    if truth is not None:
        data["truth_pose"] = _pose_source(truth, body)
        c["truth_pose"] = f"{truth.topic}: named like ground truth"
    elif data["mapping_pose"] is not None:
        data["truth_pose"] = dict(data["mapping_pose"])
        c["truth_pose"] = "no topic named like ground truth: the mapping reference scores results too"
        notes.append("truth_pose is the mapping reference: set truth_pose: null if it is not accurate enough "
                     "to score against")
    else:
        data["truth_pose"] = None
    c["mapping_pose.required"] = c["truth_pose.required"] = "false: logs without it pass (true refuses them)"
    for r in ins.topics.values():
        if r.problem:
            notes.append(f"{r.topic}: {r.problem}")
    return Guess(data, c, notes)


def _fields(rep: TopicReport) -> str:
    fields = rep.detail("fields")
    if not fields:
        return "unknown"
    return " ".join(f"{n}({POINTFIELD_TYPES.get(int(t), t)})" for n, t in
                    (f.split(":") for f in fields.split(","))) + (" organized" if rep.detail("organized") == "True" else "")


# -- writing


def _scalar(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a YAML double-quoted scalar
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_scalar(v) for v in value) + "]"
    raise InputError(f"cannot write {type(value).__name__} {value!r} into a profile")


def _comment(text: str | None) -> str:
    return f"  # {' '.join(text.split())}" if text else ""


def render_yaml(guess: Guess, header: list[str]) -> str:
    """The guess as commented YAML (block style, strings quoted)."""
    lines = [f"# {h}" for h in header]

    def emit(value: Any, key_path: str, indent: str, first_prefix: str | None = None) -> None:
        assert isinstance(value, dict)
        for i, (key, v) in enumerate(value.items()):
            prefix = first_prefix if (first_prefix is not None and i == 0) else indent
            dotted = f"{key_path}.{key}" if key_path else key
            note = guess.comments.get(dotted)
            if isinstance(v, dict):
                lines.append(f"{prefix}{key}:{_comment(note)}")
                emit(v, dotted, indent + "  ")
            elif isinstance(v, list) and v and isinstance(v[0], dict):
                lines.append(f"{prefix}{key}:{_comment(note)}")
                for j, item in enumerate(v):
                    emit(item, f"{dotted}.{j}", indent + "    ", indent + "  - ")
            else:
                lines.append(f"{prefix}{key}: {_scalar(v)}{_comment(note)}")

    emit(guess.data, "", "")
    return "\n".join(lines) + "\n"


def main(log_path: str | Path, out_path: str | Path, recover: bool = False
         ) -> tuple[Path, SensorProfile, LogInspection, Guess]:
    """Inspect ``log_path`` and write the guessed profile to ``out_path`` (atomically, only once it
    loads back and passes ``check_against`` on the log)."""
    log_path, out_path = Path(log_path), Path(out_path)
    ins = inspect_log(log_path, recover=recover)
    guess = guess_profile(ins)
    header = [f"Sensor profile of {log_path.name}, guessed by `da4ad profile` (keys: configs/profiles/sim.yaml).",
              "Each choice carries a comment; check those and the notes below before using it."]
    header += [f"NOTE: {n}" for n in guess.notes] or ["NOTE: nothing left undecided"]
    text = render_yaml(guess, header)
    with AtomicFile(out_path, "w", encoding="utf-8", newline="\n") as out:
        assert out.file is not None
        out.file.write(text)
        out.file.flush()
        profile = load_profile(out.temp_path)
        profile.check_against(log_path, {t: r.schema for t, r in ins.topics.items()})
    return out_path, profile, ins, guess


def format_inspection(ins: LogInspection) -> str:
    """A short table of what the log holds (printed by ``da4ad profile``)."""
    lines = [f"{ins.path}: {len(ins.topics)} topics, {ins.duration_s:.1f} s"]
    for r in ins.topics.values():
        extra = [f"frame {r.frame_id()}"] if r.frame_id() else []
        extra += [f"{k} {'/'.join(v)}" for k, v in r.details.items() if k not in ("fields", "child_frame")]
        if r.detail("fields"):
            extra.append(f"fields {_fields(r)}")
        if r.problem:
            extra.append(r.problem)
        lines.append(f"  {r.topic:40s} {r.schema:42s} {r.count:7d} {_rate(r):>12s}  {'; '.join(extra)}")
    if ins.static_edges:
        lines.append("  tf_static: " + ", ".join(f"{p}->{c}" for p, c in ins.static_edges))
    if ins.dynamic_edges:
        lines.append("  tf: " + ", ".join(f"{p}->{c}" for p, c in ins.dynamic_edges))
    return "\n".join(lines)
