"""The shell around the pipeline: builds it from the config, feeds it, publishes its fixes.

Everything here moves data in and out; the estimation itself is in :mod:`whonetd.core.pipeline`.
Setup problems raise :class:`~whonetd.errors.WhonetError` subclasses, which the command
line turns into one line and exit status 2.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Final

from whonetd import __version__
from whonetd.config import Config
from whonetd.core import car
from whonetd.core.model import Corrector, PhysicsOnly
from whonetd.core.pipeline import Observer, Outage, Pipeline
from whonetd.core.signals import Decoder
from whonetd.core.yawcheck import finding as yaw_finding
from whonetd.errors import ConfigError, LogError
from whonetd.shell.loaders import load_decoder, load_model
from whonetd.shell.outputs import JsonlSink, Publisher
from whonetd.shell.ratelimit import RateLimitedLogger
from whonetd.shell.record import Recorder, RecordingThread, replay_config
from whonetd.shell.replay import LogFrames, Pacer, channel_conflict

LOG = logging.getLogger(__name__)

#: In --fast replay, hand the event loop to socket clients this often (frames).
YIELD_EVERY_FRAMES = 2000
#: Paced replay: a jump between frames longer than this (either way) is not waited out;
#: the pace starts again from the frame after it, as python-can's MessageSync ``skip`` (s).
PACE_SKIP_S: Final = 10.0
#: A log whose first frame is stamped before this (2000-01-01 UTC) has no absolute
#: timestamps (can_logconvert starts at 0): its fixes would be dated 1970 (s).
ABSOLUTE_SINCE_UNIX: Final = 946684800.0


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
    log_start_unix: float | None = None  # --log-start: the UTC time of the log's first frame
    log_channel: str | None = None  # --channel in replay: read only this channel of the log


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
    rate_hz: float | None = None,
    observer: Observer | None = None,
) -> Pipeline:
    """Wire decoder, model and filter from the config (loading DBCs and model as needed).

    The one place a pipeline is built (daemon, replay, dataset, bench); ``rate_hz``
    overrides the config's output rate, ``observer`` sees the intermediate results.
    """
    pipeline = Pipeline(
        decoder or load_decoder(config),
        corrector=corrector if corrector is not None else build_corrector(config),
        wheel_radius_m=config.vehicle.wheel_radius_m,
        track_width_m=config.vehicle.track_width_m,
        antenna_forward_m=config.vehicle.antenna_forward_m,
        odometry_axle=config.vehicle.odometry_axle,
        wheelbase_m=config.vehicle.wheelbase_m,
        calibrate=config.calibrate,
        rate_hz=config.output.rate_hz if rate_hz is None else rate_hz,
        outages=outages,
        origin_unix=origin_unix,
        observer=observer,
        gnss_sigma_m=config.gnss.sigma_m,
    )
    pipeline.model_name = config.model.name if config.model is not None else "none"
    return pipeline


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
    stopped: bool = False  # a signal ended it early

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

    def __init__(
        self,
        logger: logging.Logger = LOG,
        interval_s: float = 10.0,
        label: str = "whonetd",
        *,
        channel_name: Callable[[object], str] = str,
        channel_advice: str = "name one channel in [can] channel",
    ) -> None:
        self._rlog = RateLimitedLogger(logger, interval_s=interval_s)
        self._seen: dict[str, int] = {}
        self._logger = logger
        self._label = label  # the config the yaw-rate advice is about
        self._yaw_found: str | None = None  # the last yaw-rate finding warned about
        self._channels_told: set[str] = set()  # messages whose second channel was warned of
        self._channel_name = channel_name  # a channel as the user knows it (a log's own)
        self._channel_advice = channel_advice  # how to choose one, live or in replay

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
        found = yaw_finding(pipeline.yaw_check)
        if found is not None and found[0] != self._yaw_found:  # once a finding, not a check
            self._logger.warning("%s: %s", self._label, found[1])
            self._yaw_found = found[0]
        for message, (kept, other) in pipeline.decoder.channel_conflicts.items():
            if message not in self._channels_told:
                self._channels_told.add(message)
                text = channel_conflict(
                    message, kept, other, self._channel_name, self._channel_advice
                )
                self._logger.warning("%s", text)


@dataclass(frozen=True)
class Sources:
    """What feeds the pipeline, as ?STATUS shows it: the same fields in replay and live
    (a replay has no bus errors or external GNSS, so those are 0 or "none")."""

    mode: str  # "replay" | "live"
    bus: str  # "replay", or the live bus state: up, down, connecting
    interface: str
    channel: str
    gnss: str  # the config's [gnss].source
    gnss_state: str = "none"  # gpsd/NMEA connection state
    gnss_unused: int = 0  # gpsd/NMEA fixes not fed (before the first frame, clock steps)
    gnss_device: str | None = None  # the gpsd receiver followed (None: not gpsd, or none yet)
    bus_errors: int = 0
    bus_dropped: int = 0
    bus_losses: int = 0
    internal_errors: int = 0  # frame handler failures (counted, survived)
    late_frames: int = 0
    clock_steps: int = 0
    #: the gpsd/NMEA source's own counts (NMEA rejections by reason, gpsd's bad reports)
    gnss_counters: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class StateCounts:
    """The state file as ?STATUS shows it (a replay keeps no state: all zero)."""

    enabled: bool = False
    restored: bool = False
    saves: int = 0
    save_errors: int = 0
    set_aside: int = 0


def status_of(
    pipeline: Pipeline,
    *,
    started: float,
    now: float,
    sources: Sources,
    damaged: int,
    publisher: Publisher,
    state: StateCounts = StateCounts(),
    record: Recorder | RecordingThread | None = None,
    clock_now: float | None = None,
) -> dict[str, Any]:
    """The ``?STATUS;`` object, one shape in replay and live (the server adds ``clients``
    and its own counts under ``server``). Ages count from ``clock_now`` (live: the clock)
    or from the last frame (replay); None values are omitted on the wire."""
    dec = pipeline.decoder.counters
    ref = clock_now if clock_now is not None else pipeline.last_frame_t

    def age(t: float | None) -> float | None:
        return None if t is None or ref is None else round(max(0.0, ref - t), 3)

    return {
        "uptime_s": round(now - started, 1),
        "mode": sources.mode,
        "frames": dec.frames,
        "damaged": damaged,
        "undecodable": dec.undecodable,
        "invalid": dec.invalid,
        "decode_reasons": dict(sorted(dec.by_reason.items())),
        "last_wheel_age_s": age(pipeline.last_wheel_t),
        "last_gnss_fix_age_s": age(pipeline.last_gnss_fix_t),
        "bus": sources.bus,
        "model": pipeline.model_name,
        "fixes": pipeline.counters.fixes,
        "pipeline": pipeline.counts(),
        "calibration": pipeline.filter.calibration(),
        "yaw_check": pipeline.yaw_check.status(),
        **{key: value for key, value in asdict(sources).items() if key not in ("mode", "bus")},
        "restored": state.restored,
        "state": asdict(state),
        "outputs": publisher.status(),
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
        return server.status_object(status())

    return command


class _Stopped(Exception):
    """Internal: a stop signal arrived while a paced replay was waiting."""


async def _wait(seconds: float, stop: asyncio.Event | None) -> None:
    """Sleep ``seconds``, or less when ``stop`` is set meanwhile."""
    if stop is None:
        await asyncio.sleep(seconds)
        return
    try:
        await asyncio.wait_for(stop.wait(), seconds)
    except TimeoutError:
        return
    raise _Stopped


async def replay(
    config: Config,
    options: RunOptions,
    *,
    clock: Callable[[], float] = time.monotonic,
    stop: asyncio.Event | None = None,
) -> ReplaySummary:
    """Feed a recorded log through the pipeline to the configured outputs.

    ``stop`` set (SIGTERM, SIGINT, SIGHUP) ends the replay early but cleanly: the fixes
    so far are flushed, the socket removed, and the summary returned as at the end.
    """
    assert options.replay is not None
    frames = LogFrames(options.replay, channel=options.log_channel)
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
    sources = Sources(
        mode="replay",
        bus="replay",
        interface="replay",
        channel=options.replay.name,
        gnss=config.gnss.source,
    )
    if socket_path is not None or options.tcp:
        from whonetd.shell.server import FixServer

        def server_status() -> dict:
            return status_of(
                pipeline,
                started=started,
                now=clock(),
                sources=sources,
                damaged=frames.damaged,
                publisher=publisher,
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
    bad = BadDataLog(
        label=config.label,
        channel_name=frames.channel_name,
        channel_advice="--channel picks the one to replay",
    )
    first_t: float | None = None
    shift = 0.0
    prev_t = 0.0
    stopped = False
    dropped = 0
    try:
        for count, msg in enumerate(frames, 1):
            if frames.dropped + frames.off_channel != dropped:
                pipeline.decoder.count_unmapped(frames.dropped + frames.off_channel - dropped)
                dropped = frames.dropped + frames.off_channel
            if first_t is None:
                first_t = float(msg.timestamp)
                shift = _log_shift(options, first_t)
            if shift:
                msg.timestamp += shift
            t = float(msg.timestamp)
            if pacer is not None:
                if abs(t - prev_t) > PACE_SKIP_S:
                    pacer = Pacer(options.speed, clock)
                prev_t = t
                wait = pacer.delay(t)
                if wait > 0:
                    await _wait(wait, stop)
            elif count % YIELD_EVERY_FRAMES == 0:
                await asyncio.sleep(0)
            if count % YIELD_EVERY_FRAMES == 0:
                bad.check(pipeline, frames.damaged)
            if stop is not None and stop.is_set():
                stopped = True
                break
            if recorder is not None:
                recorder.frame(msg)
            publisher.publish(pipeline.feed(msg))
            if publisher.failed and not publisher.sinks:
                break  # every output is gone (stdout's reader quit): nothing to replay for
    except _Stopped:
        stopped = True
    finally:
        try:
            pipeline.decoder.count_unmapped(frames.dropped + frames.off_channel - dropped)
            publisher.publish(pipeline.finish())
            bad.check(pipeline, frames.damaged)
        finally:
            if recorder is not None:
                recorder.close()
            if jsonl:
                publisher.close(jsonl)
            if server is not None:
                await server.close()
    if first_t is None and frames.off_channel:
        named = ", ".join(sorted(filter(None, frames.channels), key=_channel_order)) or "none"
        raise LogError(
            f"{options.replay}: no frame on channel {options.log_channel} "
            f"(the log's channels: {named})"
        )
    if first_t is None:
        raise LogError(f"{options.replay}: no readable frame in the log")
    end_t = pipeline.last_frame_t if pipeline.last_frame_t is not None else first_t + shift
    return ReplaySummary(
        path=options.replay,
        frames=frames.frames,
        damaged=frames.damaged,
        undecodable=pipeline.decoder.counters.undecodable,
        fixes=pipeline.counters.fixes,
        log_s=end_t - (first_t + shift),
        wall_s=clock() - started,
        stopped=stopped,
    )


def _channel_order(name: str) -> tuple[int, int | str]:
    """Numbered channels in their order, then named ones."""
    return (0, int(name)) if name.isdigit() else (1, name)


def _log_shift(options: RunOptions, first_t: float) -> float:
    """Seconds to add to every frame: --log-start moves the first frame there; without
    it, a log stamped from 0 is warned about once (its fixes would be dated 1970)."""
    if options.log_start_unix is not None:
        return options.log_start_unix - first_t
    if first_t < ABSOLUTE_SINCE_UNIX:
        assert options.replay is not None
        LOG.warning(
            "%s: timestamps are not absolute (first frame at %.3f s, e.g. can_logconvert "
            "output): fixes are dated from 1970-01-01; give the log's start with "
            "--log-start UTC-TIME",
            options.replay,
            first_t,
        )
    return 0.0
