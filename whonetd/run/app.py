"""The shell around the pipeline: builds it from the config, feeds it, publishes its fixes.

Everything here moves data in and out; the estimation itself is in :mod:`whonetd.core.pipeline`.
Setup problems raise :class:`~whonetd.errors.WhonetError` subclasses, which the command
line turns into one line and exit status 2.
"""

from __future__ import annotations

import asyncio
import json
import logging
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from whonetd import __version__
from whonetd.config import Config
from whonetd.core import car
from whonetd.core.fix import Fix
from whonetd.core.model import Corrector, PhysicsOnly, load_model
from whonetd.core.pipeline import Outage, Pipeline
from whonetd.core.signals import Decoder
from whonetd.errors import ConfigError, LogError
from whonetd.shell.ratelimit import RateLimitedLogger
from whonetd.shell.record import Recorder, RecordingThread, replay_config
from whonetd.shell.replay import LogFrames, Pacer

LOG = logging.getLogger(__name__)

#: In --fast replay, hand the event loop to socket clients this often (frames).
YIELD_EVERY_FRAMES = 2000


@dataclass(frozen=True)
class RunOptions:
    """What the command line adds to the config for one run."""

    outages: tuple[Outage, ...] = ()
    output_jsonl: str | None = None
    replay: Path | None = None
    fast: bool = False
    speed: float = 1.0
    socket: Path | None = None
    tcp: str | None = None


def build_corrector(config: Config) -> Corrector:
    """The configured model, or physics only when the model is ``none``."""
    if config.model is None:
        return PhysicsOnly()
    if not config.model.is_file():
        raise ConfigError(f"{config.label}: [model] path: no such file: {config.model}")
    corrector = load_model(config.model, wheel_radius_m=config.vehicle.wheel_radius_m)
    log_holdout(config.model, corrector.sidecar.metrics.get("holdout"))
    trained_for = corrector.sidecar.extra.get("car")
    if isinstance(trained_for, dict):
        differences = car.mismatches(trained_for, config)
        if differences:
            LOG.warning(
                "%s: model was trained for another car than %s describes: %s",
                config.model.name,
                config.label,
                "; ".join(differences),
            )
    return corrector


def log_holdout(model: Path, result: dict[str, Any] | None) -> None:
    """Say at start how the model did on its held-out drives (a warning if worse or unknown)."""
    from whonetd.learn.holdout import describe

    worse = not result or not result.get("windows") or bool(result.get("model_worse"))
    level = logging.WARNING if worse else logging.INFO
    suffix = ": WORSE than the filter alone" if result and result.get("model_worse") else ""
    LOG.log(level, "model %s: %s%s", model.name, describe(result), suffix)


def build_pipeline(
    config: Config,
    *,
    decoder: Decoder | None = None,
    corrector: Corrector | None = None,
    outages: tuple[Outage, ...] = (),
    origin_unix: float | None = None,
) -> Pipeline:
    """Wire decoder, model and filter from the config (loading DBCs and model as needed)."""
    pipeline = Pipeline(
        decoder or Decoder.from_config(config),
        corrector=corrector if corrector is not None else build_corrector(config),
        wheel_radius_m=config.vehicle.wheel_radius_m,
        track_width_m=config.vehicle.track_width_m,
        antenna_forward_m=config.vehicle.antenna_forward_m,
        calibrate=config.calibrate,
        rate_hz=config.output.rate_hz,
        outages=outages,
        origin_unix=origin_unix,
    )
    pipeline.model_name = config.model.name if config.model is not None else "none"
    return pipeline


class JsonlSink:
    """Every published fix as one JSON object a line, to a file or stdout (``-``)."""

    def __init__(self, target: str) -> None:
        self._own = target != "-"
        try:
            self._file: IO[str] = (
                Path(target).open("w", encoding="utf-8")  # noqa: SIM115 - lives as long as the sink
                if self._own
                else sys.stdout
            )
        except OSError as err:
            raise LogError(f"{target}: cannot write fixes: {err.strerror or err}") from None

    def publish(self, tpv: dict[str, Any]) -> None:
        """Write one TPV line."""
        self._file.write(json.dumps(tpv, separators=(",", ":")) + "\n")

    def close(self) -> None:
        """Flush, and close the file if we opened it."""
        self._file.flush()
        if self._own:
            self._file.close()


@dataclass
class Publisher:
    """Fans each fix out to the sinks (JSONL, socket server) as a TPV dict."""

    sinks: list[Any] = field(default_factory=list)

    def publish(self, fixes: list[Fix]) -> None:
        """Send fixes to every sink, oldest first."""
        for fix in fixes:
            tpv = fix.tpv()
            for sink in self.sinks:
                sink.publish(tpv)


@dataclass(frozen=True)
class ReplaySummary:
    """What one replay did, for the closing line on stderr."""

    path: Path
    frames: int
    damaged: int
    undecodable: int
    fixes: int
    log_s: float
    wall_s: float

    def line(self) -> str:
        """The contract's one summary line."""
        return (
            f"whonetd: replayed {self.path.name}: {self.frames} frames "
            f"({self.damaged} damaged, {self.undecodable} undecodable), {self.fixes} fixes, "
            f"{self.log_s:.1f} s of log in {self.wall_s:.2f} s"
        )


#: Counts that mean bad input, reported when they grow (decoder and pipeline names).
BAD_DATA: dict[str, str] = {
    "undecodable": "frames that did not decode (wrong DLC, bad payload)",
    "invalid": "decoded values outside their DBC range",
    "gnss_no_fix": "GNSS positions without a valid fix type",
    "out_of_order": "frames older than the last one",
    "gnss_rejected": "GNSS fixes rejected by the innovation gate",
    "gnss_ignored": "GNSS fixes ignored as invalid",
    "wheel_gaps": "gaps of more than 2 s between wheel frames",
    "damaged": "damaged log records",
}


class BadDataLog:
    """Logs growth of the bad-input counts, rate-limited per count, so a stream of broken
    frames shows in the log without flooding it (the counts themselves are in STATUS)."""

    def __init__(self, logger: logging.Logger = LOG, interval_s: float = 10.0) -> None:
        self._rlog = RateLimitedLogger(logger, interval_s=interval_s)
        self._seen: dict[str, int] = {}

    def check(self, pipeline: Pipeline, damaged: int = 0) -> None:
        """Compare the current counts with the last reported ones."""
        dec = pipeline.decoder.counters
        counts = {
            **pipeline.counts(),
            "undecodable": dec.undecodable,
            "invalid": dec.invalid,
            "gnss_no_fix": dec.gnss_no_fix,
            "damaged": damaged,
        }
        for key, text in BAD_DATA.items():
            total = counts.get(key, 0)
            if total < self._seen.get(key, 0):  # a fresh pipeline (the clock was set back)
                self._seen[key] = total
            new = total - self._seen.get(key, 0)
            if new > 0 and self._rlog.warning(key, "%d new %s (%d in all)", new, text, total):
                self._seen[key] = total


def status_of(
    pipeline: Pipeline,
    *,
    started: float,
    now: float,
    bus: str,
    damaged: int,
    record: Recorder | RecordingThread | None = None,
) -> dict:
    """The ``?STATUS;`` object's fields (the server adds ``clients``)."""
    dec = pipeline.decoder.counters
    flt = pipeline.filter
    last = pipeline.last_frame_t

    def age(t: float | None) -> float | None:
        return None if t is None or last is None else round(max(0.0, last - t), 3)

    return {
        "uptime_s": round(now - started, 1),
        "frames": dec.frames,
        "damaged": damaged,
        "undecodable": dec.undecodable,
        "invalid": dec.invalid,
        "last_wheel_age_s": age(pipeline.last_wheel_t),
        "last_gnss_fix_age_s": age(pipeline.last_gnss_fix_t),
        "bus": bus,
        "model": pipeline.model_name,
        "pipeline": pipeline.counts(),
        "calibration": {
            "wheel_scale": round(flt.wheel_scale, 5),
            "yaw_bias_deg_s": round(flt.yaw_bias_rad_s * 57.29577951308232, 4),
        },
        "record": record.status() if record is not None else {"state": "off"},
    }


def calibration_command(
    reset: Callable[[], None], server: Any, status: Callable[[], Mapping[str, Any]]
) -> Callable[[Any, str], dict[str, Any]]:
    """The ``?CALIBRATION={"reset":true};`` request: Unix socket only (anyone reaching the
    loopback TCP port could otherwise undo the calibration); answers the STATUS object."""
    from whonetd.shell.server import RequestError

    def command(arg: Any, kind: str) -> dict[str, Any]:
        if kind != "unix":
            raise RequestError("refused on TCP: use the Unix socket")
        if not (isinstance(arg, dict) and arg.keys() == {"reset"} and arg["reset"] is True):
            raise RequestError('expected {"reset":true}')
        reset()
        LOG.warning("calibration reset to the priors (wheel scale 1, yaw-rate bias 0)")
        return {"class": "STATUS", **status(), "clients": server.clients}

    return command


async def replay(
    config: Config,
    options: RunOptions,
    *,
    clock: Callable[[], float] = time.monotonic,
) -> ReplaySummary:
    """Feed a recorded log through the pipeline to the configured outputs."""
    assert options.replay is not None
    frames = LogFrames(options.replay)
    pipeline = build_pipeline(replay_config(config), outages=options.outages)
    frames.keep = pipeline.decoder.frame_ids  # unmapped frames are dropped before parsing
    # The log's GNSS is in its frames: recorded as mapped frames, nothing to encode.
    recorder = (
        Recorder(config.record, pipeline.decoder.frame_ids, gnss=False)
        if config.record.dir is not None
        else None
    )
    publisher = Publisher()
    jsonl = JsonlSink(options.output_jsonl) if options.output_jsonl else None
    if jsonl:
        publisher.sinks.append(jsonl)
    server = None
    started = clock()
    socket_path = options.socket
    if socket_path is not None or options.tcp:
        from whonetd.shell.server import FixServer

        def server_status() -> dict:
            return status_of(
                pipeline,
                started=started,
                now=clock(),
                bus="replay",
                damaged=frames.damaged,
                record=recorder,
            )

        server = FixServer(
            unix_path=str(socket_path) if socket_path else None,
            tcp=options.tcp,
            status=server_status,
            release=__version__,
            max_clients=config.output.max_clients,
        )
        server.add_command(
            "CALIBRATION", calibration_command(pipeline.reset_calibration, server, server_status)
        )
        await server.start()
        publisher.sinks.append(server)
    pacer = None if options.fast else Pacer(options.speed, clock)
    bad = BadDataLog()
    first_t: float | None = None
    last_t = 0.0
    dropped = 0
    try:
        for count, msg in enumerate(frames, 1):
            if frames.dropped != dropped:
                pipeline.decoder.count_unmapped(frames.dropped - dropped)
                dropped = frames.dropped
            t = float(msg.timestamp)
            if first_t is None:
                first_t = t
            last_t = max(last_t, t)
            if pacer is not None:
                wait = pacer.delay(t)
                if wait > 0:
                    await asyncio.sleep(wait)
            elif count % YIELD_EVERY_FRAMES == 0:
                await asyncio.sleep(0)
            if count % YIELD_EVERY_FRAMES == 0:
                bad.check(pipeline, frames.damaged)
            if recorder is not None:
                recorder.frame(msg)
            publisher.publish(pipeline.feed(msg))
        pipeline.decoder.count_unmapped(frames.dropped - dropped)
        publisher.publish(pipeline.finish())
        bad.check(pipeline, frames.damaged)
    finally:
        if recorder is not None:
            recorder.close()
        if jsonl:
            jsonl.close()
        if server is not None:
            await server.close()
    if first_t is None:
        raise LogError(f"{options.replay}: no readable frame in the log")
    return ReplaySummary(
        path=options.replay,
        frames=frames.frames,
        damaged=frames.damaged,
        undecodable=pipeline.decoder.counters.undecodable,
        fixes=pipeline.counters.fixes,
        log_s=last_t - first_t,
        wall_s=clock() - started,
    )
