"""The ``da4ad`` command line: argument parsing only; each subcommand calls a library function.

Errors a user can cause (Da4adError) print as one line ``da4ad: error: ...`` and exit 2; Ctrl-C
exits 130 after the outputs written so far have been closed validly.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Callable, Sequence

from da4ad import __version__
from da4ad.io.errors import Da4adError

Command = Callable[[argparse.Namespace], int]


def _int_list(text: str) -> list[int]:
    try:
        return [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated trial indices like 0,1,4; got {text!r}") from None


def _name_list(text: str) -> list[str]:
    return [part.strip() for part in text.split(",") if part.strip()]


def cmd_simulate(args: argparse.Namespace) -> int:
    from da4ad.sim.config import load_sim_config
    from da4ad.sim.drive import main as simulate

    cfg = load_sim_config(args.config, {"seed": args.seed} if args.seed is not None else None)
    manifest = simulate(cfg, Path(args.out_dir), args.trials, args.cameras, args.duration,
                        progress=not args.quiet)
    from da4ad.demo import format_manifest
    print(format_manifest(manifest))
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from da4ad.io.reader import LogReader, format_info

    reader = LogReader(args.log, recover=args.recover)
    print(format_info(reader.summary()))
    if args.recover and reader.recovery_note:
        print(reader.recovery_note)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from da4ad.demo import run_demo

    run_demo(Path(args.out), quick=args.quick)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="da4ad", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"da4ad-fusion {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("simulate", help="simulate trials of the synthetic route into MCAP logs")
    p.add_argument("out_dir", help="output folder: one .mcap per trial and manifest.json")
    p.add_argument("--config", help="simulator YAML (default: the packaged configs/sim/default.yaml)")
    p.add_argument("--trials", type=_int_list, help="trial indices, e.g. 0,1 (default: all)")
    p.add_argument("--duration", type=float, help="seconds per trial (default: the whole route)")
    p.add_argument("--cameras", type=_name_list, help="camera names or a set, e.g. front or rig3")
    p.add_argument("--seed", type=int, help="override the config's seed")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("info", help="topics, message counts, rates and time span of a log")
    p.add_argument("log", help="an MCAP file")
    p.add_argument("--recover", action="store_true", help="salvage what a damaged file holds")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("demo", help="the end-to-end demo on the embedded default")
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--quick", action="store_true", help="a short clip instead of the whole route")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    func: Command = args.func
    try:
        return func(args)
    except Da4adError as err:
        print(f"da4ad: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("da4ad: interrupted; outputs written so far are closed and valid", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
