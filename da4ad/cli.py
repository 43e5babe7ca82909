"""The ``da4ad`` command line: argument parsing only; each subcommand calls a library function.

Errors a user can cause (Da4adError) print as one line ``da4ad: error: ...`` and exit 2; Ctrl-C
exits 130 after the outputs written so far have been closed validly; SIGTERM is handled the same
way and exits 143.

Arguments are checked before any work or output: every numeric option by its argparse type
(finite, in range; a bad one is one line ``da4ad COMMAND: error: argument ...`` and exit 2),
then the order of time windows and the existence of every input file or folder (one line
``da4ad: error: ...``, exit 2), then ``--profile`` (a sensor profile: loaded strictly and checked
against every log the command reads), so that a bad command line leaves nothing behind.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path
from typing import Callable, NoReturn, Sequence

from da4ad import __version__
from da4ad.io.errors import Da4adError, InputError
from da4ad.io.outputs import handle_sigterm, interrupt_exit_code, interrupt_name
from da4ad.runtime import configure_process

Command = Callable[[argparse.Namespace], int]


class _Parser(argparse.ArgumentParser):
    """argparse, with its error on one line (the usage is one ``--help`` away)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _ranged(integer: bool = False, ge: float | None = None, gt: float | None = None,
            unit: str = "") -> Callable[[str], float | int]:
    """An argparse type: a finite number (an integer when ``integer``) >= ``ge`` / > ``gt``."""
    kind = "an integer" if integer else "a finite number"
    bound = f" >= {ge:g}" if ge is not None else f" > {gt:g}" if gt is not None else ""
    expected = f"expected {kind}{' of ' + unit if unit else ''}{bound}"

    def parse(text: str) -> float | int:
        try:
            value: float | int = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{expected}, got {text!r}") from None
        if not math.isfinite(value) or (ge is not None and value < ge) or (gt is not None and value <= gt):
            raise argparse.ArgumentTypeError(f"{expected}, got {text!r}")
        return value

    parse.__name__ = "integer" if integer else "number"
    return parse


_count = _ranged(integer=True, ge=1)  # strides, frames, iterations
_seed = _ranged(integer=True, ge=0)  # numpy's seeds are non-negative
_seconds = _ranged(ge=0.0, unit="seconds")
_positive_seconds = _ranged(gt=0.0, unit="seconds")


def _int_list(text: str) -> list[int]:
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated trial indices like 0,1,4; got {text!r}") from None
    if not values or min(values) < 0 or len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(f"expected distinct trial indices >= 0 like 0,1,4; got {text!r}")
    return values


def _name_list(text: str) -> list[str]:
    names = [part.strip() for part in text.split(",") if part.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"expected comma-separated names like front,front_left; got {text!r}")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise argparse.ArgumentTypeError(f"{', '.join(repeated)} given more than once in {text!r}")
    return names


def cmd_simulate(args: argparse.Namespace) -> int:
    from da4ad.sim.config import load_sim_config

    overrides: dict = {} if args.seed is None else {"seed": args.seed}
    if args.faults:
        preset, _, severity = args.faults.partition(":")
        overrides["faults"] = {"preset": preset, **({"severity": severity} if severity else {})}
    if args.town_style:
        overrides["town"] = {"style": args.town_style}
    cfg = load_sim_config(args.config, overrides or None)
    from da4ad.sim.drive import main as simulate  # the stage's imports, once the config loaded

    manifest = simulate(cfg, Path(args.out_dir), args.trials, args.cameras, args.duration,
                        progress=not args.quiet, segment=args.segment)
    from da4ad.demo import format_manifest
    print(format_manifest(manifest))
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from da4ad.io.loginfo import format_info
    from da4ad.io.reader import LogReader

    reader = LogReader(args.log, recover=args.recover)
    info = reader.summary(verify=not args.no_verify)
    print(format_info(info))
    if getattr(args, "profile_obj", None) is not None:
        print(f"profile {args.profile}: every topic it names is in the log")
    if args.recover and reader.recovery_note:
        print(reader.recovery_note)
    return 1 if info.damage_summary else 0  # damage that lost data


def cmd_demo(args: argparse.Namespace) -> int:
    from da4ad.demo import run_demo

    run_demo(Path(args.out), quick=args.quick)
    return 0


def _float_pair(text: str) -> tuple[float, float]:
    try:
        a, b = (float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two comma-separated numbers like 0.05,0.05; got {text!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise argparse.ArgumentTypeError(f"expected two finite numbers, got {text!r}")
    return a, b


def _drift_pair(text: str) -> tuple[float, float]:
    """--prior-drift M,DEG: two finite densities >= 0."""
    a, b = _float_pair(text)
    if a < 0 or b < 0:
        raise argparse.ArgumentTypeError(f"expected two densities >= 0 like 0.05,0.05; got {text!r}")
    return a, b


def _segment(text: str) -> tuple[float, float]:
    """--segment U0,U1: fractions of the route, 0 <= U0 < U1 <= 1."""
    a, b = _float_pair(text)
    if not 0.0 <= a < b <= 1.0:
        raise argparse.ArgumentTypeError(f"expected fractions 0 <= U0 < U1 <= 1 like 0.7,1.0; got {text!r}")
    return a, b


def _cameras_arg(names: list[str] | None) -> list[str] | None:
    """--cameras: names, or the set name rig3."""
    if names == ["rig3"]:
        return ["front", "front_left", "front_right"]
    return names


def _given(**values: object) -> dict:
    """Config overrides from the options given on the command line (None: not given)."""
    return {k: v for k, v in values.items() if v is not None}


def _command_line(words: list[str], args: argparse.Namespace, flags: tuple[str, ...]) -> str:
    """The exact command (recorded in the weights' JSON): ``words``, then every given flag."""
    import shlex

    parts = list(words)
    for flag in flags:
        value = getattr(args, flag.lstrip("-").replace("-", "_"))
        if value is not None:
            parts += [flag, str(value)]
    return " ".join(shlex.quote(x) for x in parts)


def cmd_train(args: argparse.Namespace) -> int:
    from da4ad.visual_meas.config import load_train_config

    conf = load_train_config(args.config, _given(iterations=args.iterations, device=args.device))
    from da4ad.visual_meas.train import main as train  # the stage's imports, once the config loaded

    command = _command_line(["da4ad", "train", *args.data_dir, "--out", args.out], args,
                            ("--config", "--work-dir", "--iterations", "--device", "--nproc"))
    configure_process(conf.num_threads)  # the stage's torch CPU threads (shared out by --nproc)
    out = train(conf, Path(args.data_dir[0]), Path(args.out), args.work_dir, args.resume,
                command=command, progress=not args.quiet, extra_data=[Path(d) for d in args.data_dir[1:]],
                nproc=args.nproc, **_profile_kw(args))
    from da4ad.visual_meas.distributed import torchrun_env

    if (torchrun_env() or (0,))[0] == 0:  # under torchrun, process 0 reports
        print(f"weights: {out} (+ {out.with_suffix('.json').name})")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from da4ad.visual_meas.config import load_train_config

    cal_data = str(Path(args.calibration_data).resolve()) if args.calibration_data else None
    conf = load_train_config(args.config, _given(
        device=args.device, calibration={"data_dir": cal_data} if cal_data else None))
    from da4ad.visual_meas.calibrate import recalibrate  # the stage's imports, once the config loaded
    from da4ad.visual_meas.network import default_weights_path, read_sidecar

    weights = Path(args.weights) if args.weights else default_weights_path()
    command = _command_line(["da4ad", "calibrate", args.data_dir], args,
                            ("--calibration-data", "--weights", "--out", "--config", "--work-dir", "--device"))
    configure_process(conf.num_threads)  # the stage's torch CPU threads
    out = recalibrate(conf, Path(args.data_dir), weights, args.out, args.work_dir, command=command,
                      progress=not args.quiet, **_profile_kw(args))
    cal = read_sidecar(out)["calibration"]
    print(f"calibration of {out}: {cal['method']} on {cal['samples']} {cal['segment']} frames "
          f"(route {cal['segment_m'][0]:.0f}-{cal['segment_m'][1]:.0f} m), base factor {cal['factor']:.3g}; "
          f"NEES mean {cal['nees_before']['mean']:.2f} -> {cal['nees_after']['mean']:.2f}")
    return 0


def cmd_build_map(args: argparse.Namespace) -> int:
    from da4ad.visual_meas.config import load_mapping_config

    conf = load_mapping_config(args.config, _given(cameras=_cameras_arg(args.cameras) or None,
                                                   keypoints=args.keypoints or None, spacing_m=args.spacing))
    from da4ad.visual_meas.mapping import main as build_map, read_report  # once the config loaded

    configure_process(conf.num_threads)  # the stage's torch CPU threads
    out = build_map(conf, Path(args.mapping_log), Path(args.out), args.weights, overwrite=args.overwrite,
                    progress=not args.quiet, **_profile_kw(args))
    print(read_report(out).text())
    return 0


def cmd_localize(args: argparse.Namespace) -> int:
    import json

    from da4ad.visual_meas.config import DriftConfig, load_localizer_config

    threads = load_localizer_config(args.config).num_threads
    from da4ad.visual_meas.evaluate import localize_log  # the stage's imports, once the config loaded

    configure_process(threads)  # the localizer's torch CPU threads
    drift: dict = {"mode": args.prior_mode, "seed": args.seed}
    if args.prior_drift is not None:
        drift["sigma_m"], drift["sigma_deg"] = args.prior_drift
    if args.tau is not None:
        drift["tau_s"] = None if args.tau <= 0 else args.tau
    path = localize_log(Path(args.log), Path(args.map), Path(args.out), _cameras_arg(args.cameras),
                        DriftConfig(**drift), args.config, args.weights, args.stride, progress=not args.quiet,
                        **_profile_kw(args))
    s = json.loads(path.read_text())
    a = s["accuracy"]
    print(f"{s['frames']} frames, N/A {a['na_pct']:.1f} %, horizontal RMS {a['horizontal_rms']:.3f} m, "
          f"lateral RMS {a['lateral_rms']:.3f} m, yaw RMS {a['yaw_rms_deg']:.3f} deg; "
          f"prior error RMS {s['prior_error_rms_m']:.2f} m -> {path.parent}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from da4ad.visual_meas.config import load_evaluate_config, load_localizer_config

    conf = load_evaluate_config(args.config, _given(
        frame_stride=args.frame_stride, trials=args.trials, max_frames_per_trial=args.max_frames_per_trial,
        table2=False if args.no_table2 else None, methods=args.methods,
        prior={"mode": args.prior} if args.prior else None))
    threads = load_localizer_config(None, conf.localizer).num_threads
    from da4ad.visual_meas.evaluate import main as evaluate  # the stage's imports, once the config loaded

    configure_process(threads)  # the localizer's torch CPU threads
    path = evaluate(conf, Path(args.data_dir), Path(args.map), Path(args.out), args.weights, args.map_fps,
                    progress=not args.quiet, route_log=args.route_log, **_profile_kw(args))
    print(f"tables: {path} and {path.with_suffix('.md')}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from da4ad.io.outputs import outputs_line
    from da4ad.replay_config import load_replay_config

    cfg = load_replay_config(args.config, _given(
        estimator=args.estimator or None, cameras=_cameras_arg(args.cameras) or None,
        outputs={"baseline": True} if args.baseline else None))
    if args.map is None and args.baseline:
        raise InputError("--baseline needs --map (the SIFT baseline localizes against the map)")
    from da4ad.replay import main as replay  # the stages' imports, once the config loaded

    metrics = replay(Path(args.log), Path(args.map) if args.map else None, Path(args.out), cfg,
                     args.weights,
                     args.start, args.end, args.recover, progress=not args.quiet, **_profile_kw(args))
    print((metrics.parent / "report.md").read_text())
    print(outputs_line(metrics.parent))  # what this replay committed into OUT
    return 0


def cmd_tune(args: argparse.Namespace) -> int:
    from da4ad.replay_config import load_replay_config

    cfg = load_replay_config(args.config, _given(fusion=args.base or None))
    from da4ad.tune import main as tune  # the stages' imports, once the config loaded

    out, report = tune([Path(p) for p in args.logs], Path(args.map), Path(args.out), cfg, args.weights,
                       args.start_s, args.end_s, args.keep_imu, args.error_state,
                       no_truth=args.no_truth, check=[Path(p) for p in args.check or []], seed=args.seed,
                       latency=args.latency, profile_out=Path(args.profile_out) if args.profile_out else None,
                       **_profile_kw(args))
    print(report.text())
    print(f"tuned config: {out}")
    if args.profile_out:
        print(f"profile with the camera latency: {args.profile_out}")
    return 0


def cmd_batch(args: argparse.Namespace) -> int:
    from da4ad.batch import BatchOptions, run_batch

    opts = BatchOptions(args.batch_command, Path(args.out), Path(args.map) if args.map else None,
                        Path(args.config) if args.config else None,
                        Path(args.weights) if args.weights else None, workers=args.workers,
                        address=args.address, max_retries=args.max_retries, use_ray=not args.no_ray,
                        progress=not args.quiet, compare=Path(args.compare) if args.compare else None,
                        tile_size_m=args.tile_size)
    data = run_batch(args.logs, opts)
    return 1 if data["counts"]["failed"] or (data.get("map") or {}).get("status") == "failed" else 0


def _stamp_list(text: str) -> list[int]:
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated int ns stamps like 1773144087200000000; "
                                         f"got {text!r}") from None
    if not values or min(values) < 0:
        raise argparse.ArgumentTypeError(f"expected stamps >= 0 (int ns) like 1773144087200000000; got {text!r}")
    return values


# Inputs each command reads: (argument dest, "file" | "dir"), checked to exist before any work.
_INPUTS: dict[str, tuple[tuple[str, str], ...]] = {
    "simulate": (("config", "file"),),
    "info": (("log", "file"),),
    "train": (("data_dir", "dir"), ("config", "file")),
    "calibrate": (("data_dir", "dir"), ("calibration_data", "dir"), ("weights", "file"), ("config", "file")),
    "build-map": (("mapping_log", "file"), ("config", "file"), ("weights", "file")),
    "profile": (("log", "file"),),
    "localize": (("log", "file"), ("map", "file"), ("config", "file"), ("weights", "file")),
    "evaluate": (("data_dir", "dir"), ("map", "file"), ("map_fps", "file"), ("config", "file"),
                 ("weights", "file"), ("route_log", "file")),
    "replay": (("log", "file"), ("map", "file"), ("config", "file"), ("weights", "file")),
    "tune": (("logs", "file"), ("check", "file"), ("map", "file"), ("config", "file"), ("weights", "file")),
    "visualize": (("log", "file"), ("map", "file"), ("map_log", "file"), ("config", "file"),
                  ("weights", "file")),
}
# Time windows: (start dest, end dest, the flags as the user typed them).
_WINDOWS = {"replay": ("start", "end", "--start", "--end"), "tune": ("start_s", "end_s", "--start-s", "--end-s")}


# Commands that read logs take --profile: (argument dest, "file" | "dir") of what they read.
_PROFILED: dict[str, tuple[tuple[str, str], ...]] = {
    "info": (("log", "file"),),
    "train": (("data_dir", "dir"),),
    "calibrate": (("data_dir", "dir"), ("calibration_data", "dir")),
    "build-map": (("mapping_log", "file"),),
    "localize": (("log", "file"),),
    "evaluate": (("data_dir", "dir"), ("route_log", "file")),
    "replay": (("log", "file"),),
    "tune": (("logs", "file"), ("check", "file")),
    "visualize": (("log", "file"), ("map_log", "file")),
}


def _profile_kw(args: argparse.Namespace) -> dict:
    """``{"profile": SensorProfile}`` when --profile was given, else {} (the library's default:
    the simulator's profile)."""
    profile = getattr(args, "profile_obj", None)
    return {} if profile is None else {"profile": profile}


def load_checked_profile(args: argparse.Namespace) -> None:
    """Load --profile (a ConfigError naming the file and the key) and check it against every log
    the command reads (an InputError naming the log, the profile key and the topic) into
    ``args.profile_obj`` (None without --profile), before any work or output."""
    args.profile_obj = None
    if getattr(args, "profile", None) is None:
        return
    from da4ad.io.profile import load_profile

    profile = load_profile(args.profile)
    for log in _logs_read(args):
        profile.check_log(log, recover=bool(getattr(args, "recover", False)))
    args.profile_obj = profile


def _logs_read(args: argparse.Namespace) -> list[Path]:
    """The logs a command reads: its log arguments, and the .mcap files of its data folders."""
    logs: list[Path] = []
    for dest, kind in _PROFILED.get(args.command, ()):
        value = getattr(args, dest, None)
        for item in value if isinstance(value, list) else [value]:
            if item is None:
                continue
            logs += sorted(Path(item).glob("*.mcap")) if kind == "dir" else [Path(item)]
    return logs


def check_arguments(args: argparse.Namespace) -> str:
    """"" when the parsed arguments can be run, else the one-line reason: a time window that
    ends before it starts (in seconds, as typed), or an input file or folder that is missing."""
    window = _WINDOWS.get(args.command)
    if window is not None:
        start, end = getattr(args, window[0]), getattr(args, window[1])
        if start is not None and end is not None and end <= start:
            return f"{window[3]} {end:g} s is not after {window[2]} {start:g} s"
    inputs = _INPUTS.get(args.command, ()) + ((("profile", "file"),) if args.command in _PROFILED else ())
    for dest, kind in inputs:
        value = getattr(args, dest, None)
        for item in value if isinstance(value, list) else [value]:
            if item is None:
                continue
            path, flag = Path(item), dest.upper() if dest in ("log", "logs", "data_dir", "mapping_log") \
                else "--" + dest.replace("_", "-")
            if kind == "file" and not path.is_file():
                return f"{path}: {'not a file' if path.exists() else 'no such file'} ({flag})"
            if kind == "dir" and not path.is_dir():
                return f"{path}: {'not a folder' if path.exists() else 'no such folder'} ({flag})"
            check = _CONTENT.get(dest)
            problem = check(path) if check is not None and kind == "file" else ""
            if problem:
                return f"{problem} ({flag})"
    return ""


def _content_checks() -> dict[str, Callable[[Path], str]]:
    from da4ad.io.filekind import map_problem, mcap_problem

    logs = dict.fromkeys(("log", "logs", "mapping_log", "route_log", "map_log", "check"), mcap_problem)
    return {**logs, "map": map_problem, "map_fps": map_problem}


# Input files checked by their first bytes before any stage loads (da4ad/io/filekind.py): a log
# that is no MCAP file, a map that is no SQLite database, named at once
_CONTENT = _content_checks()


def cmd_profile(args: argparse.Namespace) -> int:
    from da4ad.inspect_log import format_inspection
    from da4ad.inspect_log import main as write_profile

    out, _profile, ins, guess = write_profile(Path(args.log), Path(args.out), recover=args.recover)
    print(format_inspection(ins))
    for note in guess.notes:
        print(f"note: {note}")
    print(f"profile: {out}")
    return 0


def cmd_visualize(args: argparse.Namespace) -> int:
    from da4ad.visual_meas.config import load_localizer_config

    threads = load_localizer_config(args.config).num_threads
    from da4ad.visual_meas.visualize import main as visualize  # the stage's imports, once the config loaded

    configure_process(threads)  # the localizer's torch CPU threads
    paths = visualize(Path(args.log), Path(args.map), Path(args.out), args.frames, args.camera, args.weights,
                      args.config, stamps=args.stamps, map_log=args.map_log, seed=args.seed, **_profile_kw(args))
    print(f"{len(paths)} figures in {Path(args.out)}: " + ", ".join(p.name for p in paths))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="da4ad", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"da4ad-fusion {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("simulate", help="simulate trials of the synthetic route into MCAP logs")
    p.add_argument("out_dir", help="output folder: one .mcap per trial and manifest.json")
    p.add_argument("--config", help="simulator YAML (default: the packaged configs/sim/default.yaml)")
    p.add_argument("--trials", type=_int_list, help="trial indices, e.g. 0,1 (default: all)")
    p.add_argument("--duration", type=_positive_seconds, help="seconds per trial (default: the whole route)")
    p.add_argument("--cameras", type=_name_list, help="camera names or a set, e.g. front or rig3")
    p.add_argument("--segment", type=_segment, metavar="U0,U1",
                   help="only this part of the route, as fractions of its length (e.g. 0.7,1.0)")
    p.add_argument("--seed", type=_seed, help="override the config's seed (the route's; the town's is seed + 1)")
    p.add_argument("--town-style", metavar="STYLE",
                   help="town style: a preset of configs/sim/towns/ (old_town, suburb, downtown, industrial), "
                        "random (drawn from the town seed) or a YAML path, instead of the config's town.style")
    p.add_argument("--faults", metavar="PRESET[:SEVERITY]",
                   help="sensor faults: a preset of configs/sim/faults/ (ideal, realistic, imu_stuck, gnss_outage, "
                        "...) at low|medium|high (default medium), instead of the config's faults (trials with "
                        "their own faults keep them)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("info", help="topics, message counts, rates and time span of a log")
    p.add_argument("log", help="an MCAP file")
    p.add_argument("--recover", action="store_true",
                   help="report what a damaged file holds and what was lost (exit 1 when "
                        "damage lost data) instead of an error naming the first damage")
    p.add_argument("--no-verify", action="store_true",
                   help="trust the summary: skip reading every chunk to check its CRC (damage "
                        "inside chunks then goes unseen)")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("demo", help="the end-to-end demo on the embedded default")
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--quick", action="store_true", help="a short clip instead of the whole route")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("train", help="train the DA4AD network on simulated trials (then calibrate it)")
    p.add_argument("data_dir", nargs="+", help="simulated data folders (manifest.json + trial logs); the "
                   "first one's training segment calibrates, more folders (other towns) add their training "
                   "segments to the pairs")
    p.add_argument("--out", required=True, help="weights file to write (.safetensors; a .json lands beside it)")
    p.add_argument("--config", help="training YAML (default: the packaged configs/visual_meas/train.yaml)")
    p.add_argument("--work-dir", help="cache, checkpoints and loss log (default: DATA_DIR/da4ad_train/OUT stem)")
    p.add_argument("--resume", action="store_true", help="continue from the work folder's checkpoint")
    p.add_argument("--iterations", type=_count, help="override the config's iterations")
    p.add_argument("--device", help="cpu, cuda or auto (override the config)")
    p.add_argument("--nproc", type=_count, help="training processes on this machine (torch DDP: gloo on the CPU, "
                   "NCCL with one GPU each), each computing its share of every batch "
                   "(1 <= N <= batch_size; default 1, or torchrun's WORLD_SIZE under torchrun)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("calibrate", help="fit the covariance calibration of trained weights anew "
                                         "(the network is unchanged)")
    p.add_argument("data_dir", help="the simulated data folder the weights were trained on")
    p.add_argument("--calibration-data", help="a simulated data folder never trained on (another town, e.g. "
                   "da4ad simulate CAL --seed 11 --duration 60): fit on its whole route instead")
    p.add_argument("--weights", help="weights to calibrate (default: the shipped ones)")
    p.add_argument("--out", help="weights file to write with the new calibration (default: update the "
                                 "weights' own JSON)")
    p.add_argument("--config", help="training YAML whose data and calibration blocks apply (default: "
                                    "the packaged configs/visual_meas/train.yaml)")
    p.add_argument("--work-dir", help="calibration cache and map (default: DATA_DIR/da4ad_train/OUT stem)")
    p.add_argument("--device", help="cpu, cuda or auto (override the config)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("build-map", help="build the DA4AD map database from the mapping trial's log")
    p.add_argument("mapping_log", help="the mapping trial's MCAP (with LiDAR)")
    p.add_argument("--out", required=True, help="map database to write (SQLite)")
    p.add_argument("--config", help="mapping YAML (default: the packaged configs/visual_meas/mapping.yaml)")
    p.add_argument("--cameras", type=_name_list, help="camera names or rig3 (default: the config's)")
    p.add_argument("--keypoints", choices=["wfps", "fps", "topk", "random"], help="keypoint selection")
    p.add_argument("--spacing", type=_ranged(gt=0.0, unit="metres"), help="metres between map frames")
    p.add_argument("--weights", help="network weights (default: the shipped ones)")
    p.add_argument("--overwrite", action="store_true", help="replace a file at OUT that is not a map")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_build_map)

    p = sub.add_parser("localize", help="visual-only DA4AD over a log with a drifting prior")
    p.add_argument("log", help="an online trial's MCAP (ground truth gives the prior and the errors)")
    p.add_argument("--map", required=True, help="map database")
    p.add_argument("--out", required=True, help="output folder: localize.csv and summary.json")
    p.add_argument("--cameras", type=_name_list, help="camera names or rig3 (default: the map's first)")
    p.add_argument("--prior-drift", type=_drift_pair, metavar="M,DEG",
                   help="random-walk density of the prior error, m/sqrt(s),deg/sqrt(s) (default 0.05,0.05)")
    p.add_argument("--prior-mode", choices=["random_walk", "chained"], default="random_walk",
                   help="ground truth + drifting error, or the previous estimate + noisy increments")
    p.add_argument("--tau", type=_ranged(unit="seconds"),
                   help="Gauss-Markov time constant of the drift, s (0: pure random walk)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the prior error")
    p.add_argument("--stride", type=_count, default=1, help="localize every n-th frame")
    p.add_argument("--config", help="localizer YAML (default: the packaged configs/visual_meas/localizer.yaml)")
    p.add_argument("--weights", help="network weights (default: the shipped ones)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_localize)

    p = sub.add_parser("evaluate", help="Tables 1 and 2 on the held-out segment of the online trials")
    p.add_argument("data_dir", help="a simulated data folder (manifest.json + trial logs)")
    p.add_argument("--map", required=True, help="map database (WFPS; with the rig for the 3-camera rows)")
    p.add_argument("--out", required=True, help="output folder: evaluation.json/.md and per-frame CSVs")
    p.add_argument("--map-fps", help="FPS map for Table 2 (default: built into OUT)")
    p.add_argument("--config", help="evaluation YAML (default: the packaged configs/visual_meas/evaluate.yaml)")
    p.add_argument("--weights", help="network weights (default: the shipped ones)")
    p.add_argument("--trials", type=_int_list, help="online trials, e.g. 1,2 (default: all but 0)")
    p.add_argument("--frame-stride", type=_count, help="every n-th held-out frame")
    p.add_argument("--max-frames-per-trial", type=_count, help="cap per trial")
    p.add_argument("--no-table2", action="store_true", help="skip the WFPS/FPS x weighted/reduce table")
    p.add_argument("--methods", type=_name_list, help="e.g. da4ad_1cam,sift_1cam (default: the config's)")
    p.add_argument("--prior", choices=["chained", "uniform"],
                   help="chained: the paper's (previous estimate + increment); uniform: +-1 m offsets per frame")
    p.add_argument("--route-log", help="log whose ground truth defines the route's arc length (default: "
                   "DATA_DIR's trial 0; name the full route's mapping log for --segment data)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_evaluate)
    p = sub.add_parser("replay", help="fuse a log (IMU + DA4AD + GNSS) against a map: fused.mcap, fused.tum, report")
    p.add_argument("log", help="an online trial's MCAP")
    p.add_argument("--map", help="map database (from build-map); without it: GNSS + IMU only "
                                 "(the fusion preset gnss_imu)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--config", help="replay YAML (default: the packaged configs/replay/default.yaml)")
    p.add_argument("--estimator", choices=["eskf", "smoother"],
                   help="override the config's estimator (smoother with the default preset: the "
                        "smoother preset, which models the measurement errors as white)")
    p.add_argument("--cameras", type=_name_list, help="camera names or rig3 (default: the config's)")
    p.add_argument("--start", type=_seconds, help="seconds after the log's start to begin")
    p.add_argument("--end", type=_positive_seconds, help="seconds after the log's start to stop")
    p.add_argument("--recover", action="store_true", help="salvage what a damaged log holds")
    p.add_argument("--baseline", action="store_true", help="also score the SIFT + PnP baseline")
    p.add_argument("--weights", help="network weights (default: the shipped ones)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_replay)
    p = sub.add_parser("tune", help="search the fusion noise parameters on logs with ground truth "
                       "(or without: --no-truth)")
    p.add_argument("logs", nargs="+", help="online trials' MCAP files (with ground truth, unless --no-truth)")
    p.add_argument("--map", required=True, help="map database")
    p.add_argument("--out", required=True, help="tuned fusion YAML to write")
    p.add_argument("--config", help="replay YAML (default: the packaged one)")
    p.add_argument("--base", help="base fusion preset or YAML (default: the replay config's)")
    p.add_argument("--weights", help="network weights (default: the shipped ones)")
    p.add_argument("--start-s", type=_seconds, help="use each log from this many seconds after its start")
    p.add_argument("--end-s", type=_positive_seconds,
                   help="... up to this many seconds (e.g. the training segment only)")
    p.add_argument("--keep-imu", action="store_true",
                   help="search only the DA4AD inflation and gate; keep the base config's IMU densities")
    p.add_argument("--error-state", action="store_true",
                   help="also search the correlated-error states of DA4AD and GNSS "
                        "(visual.error_state, gnss.error_state: fraction, time)")
    p.add_argument("--no-truth", action="store_true",
                   help="the logs need no ground truth: tune from each sensor's NIS and the whiteness "
                        "of its innovations alone")
    p.add_argument("--check", nargs="+", metavar="LOG",
                   help="with --no-truth: logs with ground truth on which the base and the tuned "
                        "config are scored (horizontal RMS, NEES)")
    p.add_argument("--seed", type=_seed, default=0, help="with --no-truth: seed of the search order")
    p.add_argument("--latency", action="store_true",
                   help="first estimate a constant camera latency (exposure to stamp) on top of the "
                        "profile's, and tune the noise with the DA4AD results re-stamped by it")
    p.add_argument("--profile-out", metavar="PROFILE",
                   help="with --latency: write the sensor profile (--profile's, or the simulator's) "
                        "with cameras[].latency_s moved by the estimate")
    p.set_defaults(func=cmd_tune)
    p = sub.add_parser("batch", help="one command over many logs (a folder, a glob or a manifest), one task "
                       "per log on Ray (or a process pool), skipping what an earlier run completed; "
                       "fleet.json and the fleet report")
    p.add_argument("batch_command", choices=["replay", "evaluate", "localize", "tune", "build-map"],
                   metavar="COMMAND", help="replay, evaluate, localize or tune (each log on its own), or "
                   "build-map (the logs as one map: a task per square tile, merged into OUT/map.db)")
    p.add_argument("logs", nargs="+", metavar="LOGS",
                   help="MCAP files, folders, glob patterns or manifests (.txt: a path a line; .json: a "
                        "list); data folders for evaluate")
    p.add_argument("--out", required=True, help="fleet folder: one folder per log (LOGSTEM-KEY), fleet.json, "
                                                "fleet_report.md/.json/.png")
    p.add_argument("--map", help="map database (replay without it: GNSS + IMU)")
    p.add_argument("--config", help="the command's YAML (default: its packaged one)")
    p.add_argument("--weights", help="network weights (default: the shipped ones)")
    p.add_argument("--workers", type=_count, default=2, help="tasks at once on this machine (default 2)")
    p.add_argument("--address", help="a running Ray cluster (e.g. auto, or HEAD:6379) instead of Ray in "
                                     "this process")
    p.add_argument("--max-retries", type=_ranged(integer=True, ge=0), default=1,
                   help="times a failed task is tried again (default 1)")
    p.add_argument("--no-ray", action="store_true", help="a local process pool even when Ray is installed")
    p.add_argument("--compare", help="an earlier fleet.json: which logs got better or worse")
    p.add_argument("--tile-size", type=_ranged(gt=0.0, unit="metres"), default=200.0,
                   help="build-map: edge of the square map tiles, m (default 200)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_batch)
    p = sub.add_parser("visualize", help="the paper's Figure 4 for a few online frames: images, heatmaps, "
                       "descriptor PCA, keypoints, the localizer's marginals (PNG)")
    p.add_argument("log", help="an online trial's MCAP (its ground truth gives the prior and the truth)")
    p.add_argument("--map", required=True, help="map database (from build-map)")
    p.add_argument("--out", required=True, help="output folder for the PNGs")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--frames", type=_count, default=4, help="frames evenly spaced over the log (default 4)")
    which.add_argument("--stamps", type=_stamp_list, help="comma-separated stamps (int ns): the first frame at "
                       "or after each")
    p.add_argument("--camera", default="front", help="camera name (default: front)")
    p.add_argument("--map-log", help="the mapping log for the map images (default: found beside the map or LOG)")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the prior offsets")
    p.add_argument("--config", help="localizer YAML (default: the packaged configs/visual_meas/localizer.yaml)")
    p.add_argument("--weights", help="network weights (default: the shipped ones)")
    p.set_defaults(func=cmd_visualize)

    p = sub.add_parser("profile", help="inspect a log (schemas, rates, frame ids, tf trees, image encodings, "
                       "NavSatFix covariance types) and write a best-guess sensor profile")
    p.add_argument("log", help="an MCAP file (any ROS 2 log)")
    p.add_argument("--out", required=True, help="profile YAML to write (commented; check the notes at its top)")
    p.add_argument("--recover", action="store_true", help="inspect what a damaged file holds")
    p.set_defaults(func=cmd_profile)
    for name, sp in sub.choices.items():
        if name in _PROFILED:
            sp.add_argument("--profile", help="sensor profile YAML: where the topics and frames are in the "
                                              "log(s) (default: the simulator's, configs/profiles/sim.yaml; "
                                              "write one with da4ad profile LOG --out FILE)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    func: Command = args.func
    problem = check_arguments(args)
    if problem:
        print(f"da4ad: error: {problem}", file=sys.stderr)
        return 2
    configure_process()  # OpenMP wait policy and malloc before torch loads (da4ad/runtime.py)
    try:
        with handle_sigterm():  # SIGTERM as Ctrl-C: through the outputs' guard (da4ad/io/outputs.py)
            load_checked_profile(args)
            return func(args)
    except Da4adError as err:
        print(f"da4ad: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"da4ad: interrupted ({interrupt_name()}); outputs written so far are closed and valid "
              "(an unfinished one is marked incomplete)", file=sys.stderr)
        return interrupt_exit_code()


if __name__ == "__main__":
    sys.exit(main())
