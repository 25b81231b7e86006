"""``whonetd``: the command line (contract section 1).

The only place that turns setup errors into a message: one line naming the file and
the fault on stderr, exit status 2, no traceback (the systemd unit does not restart on 2).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
import os
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

from whonetd import __version__
from whonetd.config import Config, default_config_path, load_config
from whonetd.core.pipeline import Outage
from whonetd.errors import ConfigError, WhonetError
from whonetd.run.args import Parser

if TYPE_CHECKING:
    from whonetd.run.app import ReplaySummary, RunOptions

EXIT_SETUP = 2
RECORD_DEFAULT = Path("\0default")  # --record without a DIR
LOG_LEVELS = ("debug", "info", "warning", "error", "critical")


def build_parser() -> argparse.ArgumentParser:
    """The contract's options, in its order."""
    p = Parser(
        prog="whonetd",
        description="Wheel-odometry dead reckoning on the CAN bus, corrected by WhONet; "
        "publishes gpsd-style TPV fixes.",
    )
    p.add_argument("--version", action="version", version=f"whonetd {__version__}")
    p.add_argument(
        "--config",
        type=Path,
        help="TOML config (default /etc/whonetd/whonetd.toml "
        "if it exists, else the packaged default)",
    )
    p.add_argument(
        "--dbc",
        type=Path,
        action="append",
        default=[],
        help="a DBC file added to the config's [can].dbc (repeatable)",
    )
    p.add_argument("--model", help="ONNX model file, or 'none' for physics only")
    p.add_argument(
        "--no-calibrate", action="store_true", help="freeze wheel scale at 1 and yaw-rate bias at 0"
    )
    p.add_argument("--interface", help="python-can interface of the live bus")
    p.add_argument(
        "--channel", help="channel of the live bus; in replay, the log's channel to read"
    )
    p.add_argument("--bitrate", type=int, help="bitrate of the live bus")
    p.add_argument(
        "--replay",
        type=Path,
        metavar="LOG",
        help="replay a recorded log (.asc .blf .log .trc .csv .mf4)",
    )
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--fast", action="store_true", help="replay as fast as possible")
    pace.add_argument("--speed", type=float, metavar="FACTOR", help="replay FACTOR times faster")
    p.add_argument(
        "--outage",
        action="append",
        default=[],
        metavar="START:DURATION",
        help="ignore GNSS in [START, START+DURATION) s from the first frame",
    )
    p.add_argument(
        "--socket",
        nargs="?",
        const="",
        metavar="PATH",
        help="Unix socket for fixes (overrides the config); alone: the default path, "
        "also in replay (the one whonetctl asks)",
    )
    p.add_argument(
        "--output-jsonl", metavar="PATH", help="write every fix as JSON lines ('-' = stdout)"
    )
    p.add_argument(
        "--log-start",
        metavar="UTC-TIME",
        help="replay: the UTC time of the log's first frame (ISO 8601 or UNIX seconds), for "
        "logs stamped from 0 such as can_logconvert's",
    )
    p.add_argument("--log-level", default="warning", type=str.lower, choices=LOG_LEVELS)
    p.add_argument(
        "--record",
        nargs="?",
        const=RECORD_DEFAULT,
        type=Path,
        metavar="DIR",
        help="record rotating BLF training logs in DIR (default: [record] dir, "
        "else $STATE_DIRECTORY/record)",
    )
    p.add_argument(
        "--record-all", action="store_true", help="with --record: every frame, not only mapped"
    )
    return p


def parse_outage(text: str) -> Outage:
    """``START:DURATION`` in seconds, both finite, duration > 0."""
    start, sep, duration = text.partition(":")
    try:
        if not sep:
            raise ValueError
        outage = Outage(float(start), float(duration))
    except ValueError:
        raise ConfigError(
            f"command line: --outage {text!r}: expected START:DURATION in seconds"
        ) from None
    if (
        not (math.isfinite(outage.start_s) and math.isfinite(outage.duration_s))
        or outage.duration_s <= 0
    ):
        raise ConfigError(
            f"command line: --outage {text!r}: START and DURATION must be finite, DURATION > 0"
        )
    return outage


def resolve_config(args: argparse.Namespace) -> Config:
    """The config file with the command line's overrides applied."""
    config = load_config(args.config if args.config else default_config_path())
    changes: dict[str, object] = {}
    can = config.can
    if args.dbc:
        for path in args.dbc:
            if not path.is_file():
                raise ConfigError(f"command line: --dbc {path}: no such file")
        can = type(can)(
            can.interface, can.channel, can.bitrate, (*can.dbc, *(p.resolve() for p in args.dbc))
        )
    if args.interface or args.channel or args.bitrate:
        can = type(can)(
            args.interface or can.interface,
            args.channel or can.channel,
            args.bitrate if args.bitrate else can.bitrate,
            can.dbc,
        )
    changes["can"] = can
    if args.model is not None:
        if args.model == "none":
            changes["model"] = None
        else:
            model = Path(args.model)
            if not model.is_file():
                raise ConfigError(f"command line: --model {model}: no such file")
            changes["model"] = model.resolve()
    if args.no_calibrate:
        changes["calibrate"] = False
    if args.record_all and args.record is None and config.record.dir is None:
        raise ConfigError("command line: --record-all goes with --record DIR")
    if args.record is not None or args.record_all:
        from dataclasses import replace

        from whonetd.shell.record import default_record_dir

        record = config.record
        if args.record == RECORD_DEFAULT:
            record = replace(record, dir=default_record_dir(record, os.environ))
        elif args.record is not None:
            record = replace(record, dir=args.record.resolve())
        changes["record"] = replace(record, all_frames=record.all_frames or args.record_all)
    return config.with_changes(**changes)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``whonetd`` console script."""
    try:
        args = build_parser().parse_args(argv)
        logging.basicConfig(
            level=args.log_level.upper(), format="whonetd: %(levelname)s: %(name)s: %(message)s"
        )
        if args.speed is not None and not (math.isfinite(args.speed) and args.speed > 0):
            raise ConfigError(f"command line: --speed {args.speed}: must be > 0")
        outages = tuple(parse_outage(text) for text in args.outage)
        config = resolve_config(args)
        return _run(args, config, outages)
    except WhonetError as err:
        print(f"whonetd: {err}", file=sys.stderr)
        return EXIT_SETUP
    except KeyboardInterrupt:
        return 130


def _run(args: argparse.Namespace, config: Config, outages: tuple[Outage, ...]) -> int:
    from whonetd.run.app import RunOptions
    from whonetd.shell.server import serve_default_socket

    if args.replay is None:
        if args.fast or args.speed is not None:
            raise ConfigError("command line: --fast and --speed pace a --replay, not the live bus")
        from whonetd.run.daemon import run_live

        return run_live(config, args, outages)
    if args.socket:
        socket: Path | None = Path(args.socket)
    elif config.output.socket is not None or args.socket == "":
        socket = serve_default_socket(config.output.socket)
    else:
        socket = None  # a replay serves no socket unless asked (no privileges needed)
    options = RunOptions(
        outages=outages,
        output_jsonl=args.output_jsonl,
        replay=args.replay,
        fast=args.fast,
        speed=args.speed or 1.0,
        socket=socket,
        tcp=config.output.tcp if socket is not None else None,
        log_start_unix=parse_log_start(args.log_start) if args.log_start else None,
        log_channel=args.channel,
    )
    summary = asyncio.run(_replay_until_signal(config, options))
    print(summary.line(), file=sys.stderr)
    return 0


async def _replay_until_signal(config: Config, options: RunOptions) -> ReplaySummary:
    """Replay with SIGTERM, SIGINT and SIGHUP ending it cleanly (outputs flushed, socket
    removed, summary printed), as they stop the live daemon."""
    from whonetd.run.app import replay
    from whonetd.run.daemon import STOP_SIGNALS

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in STOP_SIGNALS:
        with contextlib.suppress(ValueError, RuntimeError):  # not the main thread (tests)
            loop.add_signal_handler(signum, stop.set)
    try:
        return await replay(config, options, stop=stop)
    finally:
        for signum in STOP_SIGNALS:
            with contextlib.suppress(ValueError, RuntimeError):
                loop.remove_signal_handler(signum)


def parse_log_start(text: str) -> float:
    """``--log-start``: ISO 8601 (UTC unless it says otherwise) or UNIX seconds."""
    try:
        value = float(text)
    except ValueError:
        try:
            stamp = datetime.fromisoformat(text.replace("Z", "+00:00"))
        except ValueError:
            raise ConfigError(
                f"command line: --log-start {text!r}: expected an ISO 8601 UTC time "
                "(2026-12-12T10:00:00Z) or UNIX seconds"
            ) from None
        if stamp.tzinfo is None:
            stamp = stamp.replace(tzinfo=UTC)
        value = stamp.timestamp()
    if not math.isfinite(value):
        raise ConfigError(f"command line: --log-start {text!r}: not a finite time")
    return value


if __name__ == "__main__":
    sys.exit(main())
