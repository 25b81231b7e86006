"""The live daemon: bus and GNSS in, fixes out on the socket, state kept across restarts.

:class:`Daemon` is the asyncio shell around one :class:`~whonetd.core.pipeline.Pipeline`. Frames
from :class:`~whonetd.shell.live.LiveBus` and fixes from a gpsd or NMEA source are fed in time
order on the event loop's thread; a tick every ``1/rate_hz`` s of the clock advances the
pipeline to ``now - latency margin`` so fixes keep coming while the bus is silent (the
pipeline emits each grid time once, whoever triggers it). The clock is the frames' clock,
:func:`time.time` (socketcan stamps frames with the kernel's realtime clock); ``t`` counts
from start. Nothing on the hot path blocks: the server's publish only queues bytes.

systemd: ``READY=1`` once the socket listens, ``WATCHDOG=1`` from the tick (a stalled loop
stops the pings), ``STATUS=`` now and then, ``STOPPING=1`` on SIGTERM, SIGINT or SIGHUP;
then the state is saved, the server closed and the process exits 0.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import logging
import os
import signal
import time
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Final

from can import Message

from whonetd import __version__
from whonetd.config import Config
from whonetd.core import car
from whonetd.core.fix import Fix
from whonetd.core.pipeline import Outage, Pipeline
from whonetd.core.samples import GnssFix
from whonetd.errors import StateError, WhonetError
from whonetd.run.app import (
    BadDataLog,
    Sources,
    StateCounts,
    build_pipeline,
    calibration_command,
    status_of,
)
from whonetd.shell import notify, state
from whonetd.shell.backoff import BACKOFF_INITIAL_S, BACKOFF_MAX_S
from whonetd.shell.gnss import GpsdClient, NmeaSerialReader, source_from_config
from whonetd.shell.live import BusFactory, LiveBus, bus_factory
from whonetd.shell.loaders import load_decoder
from whonetd.shell.outputs import JsonlSink, Publisher
from whonetd.shell.ratelimit import RateLimitedLogger
from whonetd.shell.record import Recorder, RecordingThread

LOG = logging.getLogger(__name__)

#: While the bus is silent, fixes are emitted up to this long before the clock's now, so a
#: frame still on its way (kernel, reader thread, a loop that fell behind) lands before its
#: fix. While frames flow they drive the fixes and this costs nothing; it only delays the
#: fixes of a silent bus (s).
LATENCY_MARGIN_S: Final = 0.25
SAVE_INTERVAL_S: Final = 5.0  # s between state saves (monotonic)
STATUS_INTERVAL_S: Final = 10.0  # s between sd_notify STATUS= lines (monotonic)
PENDING_GNSS: Final = 100  # external fixes waiting for the frames to catch up
STATE_KEY: Final = "pipeline"
#: A frame stamped this much before the previous one means the clock was set back (s).
CLOCK_STEP_S: Final = 1.0
#: Signals that stop the daemon cleanly (state saved, socket removed, exit 0). SIGHUP
#: reloads nothing yet: it stops like SIGTERM, so systemd or a closed terminal never
#: leaves the socket behind or loses the last state.
STOP_SIGNALS: Final = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)

Clock = Callable[[], float]


@dataclasses.dataclass(frozen=True)
class DaemonOptions:
    """What the command line and the environment add to the config for a live run."""

    outages: tuple[Outage, ...] = ()
    socket: Path | None = None
    tcp: str | None = None
    output_jsonl: str | None = None
    state_path: Path | None = None
    latency_margin_s: float = LATENCY_MARGIN_S
    save_interval_s: float = SAVE_INTERVAL_S
    status_interval_s: float = STATUS_INTERVAL_S
    backoff_initial_s: float = BACKOFF_INITIAL_S
    backoff_max_s: float = BACKOFF_MAX_S


def live_config(config: Config) -> Config:
    """The config as the live decoder needs it: CAN GNSS roles dropped unless source is "can".

    With gpsd, NMEA or no GNSS, positions on the bus (if the DBC has them) are not used,
    and their frames are not even let through the bus filters.
    """
    if config.gnss.source == "can":
        return config
    return config.without_can_gnss()


class Daemon:
    """One live run: pipeline, bus, GNSS source, server, sinks, state file and sd_notify.

    :param config: the validated config (flags applied).
    :param options: outages, outputs, state path and timing.
    :param clock: the frames' clock, UNIX seconds (default :func:`time.time`); it stamps
        gpsd/NMEA fixes and drives the tick. Tests pass a faster one.
    :param monotonic: seconds for intervals (uptime, saves, watchdog).
    :param bus: factory opening the bus; default from ``[can]`` with the decoder's filters.
    :param env: the environment (NOTIFY_SOCKET, WATCHDOG_USEC).

    Setup errors (model, DBC, state directory, socket) raise
    :class:`~whonetd.errors.WhonetError` from the constructor or from :meth:`run` before
    ``READY=1``.
    """

    def __init__(
        self,
        config: Config,
        options: DaemonOptions,
        *,
        clock: Clock = time.time,
        monotonic: Clock = time.monotonic,
        bus: BusFactory | None = None,
        env: Mapping[str, str] = os.environ,
    ) -> None:
        """Build the pipeline and sources; nothing is opened or bound yet."""
        self.config = live_config(config)
        self.options = options
        self.clock = clock
        self.monotonic = monotonic
        self.env = env
        decoder = load_decoder(self.config)
        self.pipeline: Pipeline = build_pipeline(
            self.config, decoder=decoder, outages=options.outages
        )
        can_cfg = self.config.can
        record = self.config.record
        self.recorder: RecordingThread | None = None
        self._recorder = (
            Recorder(record, decoder.frame_ids, gnss=self.config.gnss.source in ("gpsd", "nmea"))
            if record.dir is not None
            else None
        )
        # --record-all: the bus passes every frame; the decoder drops the unmapped ones.
        wanted = [] if record.dir is not None and record.all_frames else decoder.frame_ids
        fd = decoder.needs_fd if can_cfg.fd is None else can_cfg.fd
        if fd:
            LOG.info("%s: CAN FD frames received too", can_cfg.channel)
        self.bus = LiveBus(
            bus if bus is not None else bus_factory(can_cfg, wanted, fd=fd),
            self._on_frame,
            label=f"{can_cfg.interface} {can_cfg.channel}",
            setup_label=f"{self.config.label}: [can] interface {can_cfg.interface!r}",
            backoff_initial_s=options.backoff_initial_s,
            backoff_max_s=options.backoff_max_s,
        )
        self.gnss: GpsdClient | NmeaSerialReader | None = source_from_config(
            self.config.gnss, clock=clock
        )
        model_bytes = self.config.model.read_bytes() if self.config.model is not None else None
        #: What the calibration belongs to: [vehicle], wheel/yaw mapping, model file.
        self.fingerprint = car.fingerprint(self.config, model_bytes)
        self.publisher = Publisher()
        self.server: Any = None
        self.jsonl: JsonlSink | None = None
        self.restored = False
        self.started_unix: float | None = None
        self.started_mono = monotonic()
        self.state_saves = 0
        self.state_errors = 0
        self.state_set_aside = 0  # state files that could not be trusted at start
        self.gnss_before_bus = 0  # gpsd/NMEA fixes before the first frame (no grid yet)
        self.gnss_dropped = 0  # gpsd/NMEA fixes dropped: pending overflow or a clock step
        self.late_frames = 0  # frames stamped at or before a fix already published
        self.clock_steps = 0  # times the frames' clock was set back
        self._save_task: asyncio.Task[bool] | None = None
        self._pending_gnss: deque[GnssFix] = deque()
        self._frames_at_save = 0
        self._rlog = RateLimitedLogger(LOG)
        self._bad_data = BadDataLog(label=self.config.label)
        self.ready = asyncio.Event()  # set once the server listens and the bus was tried

    # --- the event loop's work ---------------------------------------------------------

    def _on_frame(self, msg: Message) -> None:
        """A frame from the bus: earlier external GNSS first, then the frame; publish fixes."""
        t = float(msg.timestamp)
        last = self.pipeline.last_frame_t
        if last is not None and t < last - CLOCK_STEP_S:
            self._clock_stepped_back(t, last)
        if self._pending_gnss:
            self._flush_gnss(t)
        latest = self.pipeline.latest
        if latest is not None and t <= latest.time_unix:
            self.late_frames += 1
        if self.recorder is not None:
            self.recorder.frame(msg)
        self.publisher.publish(self.pipeline.feed(msg))

    def _clock_stepped_back(self, t: float, last: float) -> None:
        """The frames' clock was set back (NTP, GNSS time at boot): carry the state over.

        A pipeline only moves forward in time, so every later frame would be counted out of
        order. A fresh one continues from the old one's snapshot with the origin moved by
        the step, so ``t`` keeps counting from start and outage windows stay where they were.
        """
        step = t - last
        self.clock_steps += 1
        self._rlog.warning(
            "clock_step", "frame clock stepped back by %.1f s: continuing from the state", -step
        )
        old = self.pipeline
        snap = old.snapshot()
        origin = None if old.origin_unix is None else old.origin_unix + step
        fresh = build_pipeline(
            self.config,
            decoder=old.decoder,
            corrector=old.corrector,
            outages=self.options.outages,
            origin_unix=origin,
        )
        if snap is not None:
            fresh.restore(snap, 0.0, resume_t=old.latest.t if old.latest is not None else 0.0)
        fresh.counters = old.counters
        self.pipeline = fresh
        self.gnss_dropped += len(self._pending_gnss)
        self._pending_gnss.clear()

    def _on_gnss(self, fix: GnssFix) -> None:
        """A gpsd/NMEA fix: held until the frames (or the tick) pass its time."""
        if len(self._pending_gnss) >= PENDING_GNSS:
            self._pending_gnss.popleft()
            self.gnss_dropped += 1
        self._pending_gnss.append(fix)

    def _flush_gnss(self, until_t: float) -> None:
        """Feed external fixes stamped at or before ``until_t`` (s), oldest first."""
        pending = self._pending_gnss
        while pending and pending[0].t <= until_t:
            fix = pending.popleft()
            if self.pipeline.grid_t0 is None:
                self.gnss_before_bus += 1
                continue
            if self.recorder is not None:
                self.recorder.gnss(fix)
            self.publisher.publish(self.pipeline.feed_gnss(fix))

    def tick(self) -> list[Fix]:
        """Advance to the clock's now minus the latency margin; publish and return the fixes.

        Frames the reader thread already holds are fed first, so a loop that fell behind
        does not publish fixes ahead of frames it has not looked at yet.
        """
        self.bus.deliver()
        until = self.clock() - self.options.latency_margin_s
        self._flush_gnss(until)
        fixes = self.pipeline.advance(until)
        self.publisher.publish(fixes)
        self._bad_data.check(self.pipeline)
        return fixes

    # --- status ------------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """The ``?STATUS;`` object (the server adds ``clients``); ages against the clock."""
        counters = self.bus.counters
        sources = Sources(
            mode="live",
            bus=self.bus.state,
            interface=self.config.can.interface,
            channel=self.config.can.channel,
            gnss=self.config.gnss.source,
            gnss_state=self.gnss.state if self.gnss is not None else "none",
            gnss_unused=self.gnss_before_bus + self.gnss_dropped,
            gnss_counters=dict(self.gnss.counters) if self.gnss is not None else {},
            gnss_device=self.gnss.devices.following if isinstance(self.gnss, GpsdClient) else None,
            bus_errors=counters.error_frames + counters.recv_errors,
            bus_dropped=counters.dropped,
            bus_losses=counters.losses,
            internal_errors=counters.handler_errors,
            late_frames=self.late_frames,
            clock_steps=self.clock_steps,
        )
        return status_of(
            self.pipeline,
            started=self.started_mono,
            now=self.monotonic(),
            sources=sources,
            damaged=0,
            publisher=self.publisher,
            state=StateCounts(
                enabled=self.state_path() is not None,
                restored=self.restored,
                saves=self.state_saves,
                save_errors=self.state_errors,
                set_aside=self.state_set_aside,
            ),
            record=self.recorder,
            clock_now=self.clock(),
        )

    def reset_calibration(self) -> None:
        """Wheel scale and yaw-rate bias back to their priors (a tyre change); saved with the
        next state save."""
        self.pipeline.reset_calibration()

    def status_line(self) -> str:
        """One line for ``systemctl status`` (sd_notify STATUS=)."""
        latest = self.pipeline.latest
        where = "no fix yet" if latest is None else latest.summary()
        cal = self.pipeline.filter.calibration()
        return (
            f"bus {self.bus.state}, {self.pipeline.decoder.counters.frames} frames, {where}, "
            f"scale {cal['wheel_scale']:.4f} +- {cal['wheel_scale_sigma']:.4f}, "
            f"yaw bias {cal['yaw_bias_deg_s']:.3f} +- {cal['yaw_bias_sigma_deg_s']:.3f} deg/s"
        )

    # --- state file --------------------------------------------------------------------

    def state_path(self) -> Path | None:
        """The state file: the option, else the config's, else $STATE_DIRECTORY/state.json."""
        if self.options.state_path is not None:
            return self.options.state_path
        return state.default_state_path(self.config.state, self.env)

    def restore_state(self, path: Path) -> bool:
        """Resume from the state file; one whose snapshot cannot be restored is set aside."""
        now = self.clock()
        data = state.load_state(path, now, required=(STATE_KEY,))
        if data is None:
            return False
        snap = data[STATE_KEY]
        try:
            if not isinstance(snap, dict):
                raise ValueError("pipeline snapshot is not an object")
            self.pipeline.restore(snap, float(data["age_s"]))
        except (ValueError, TypeError, KeyError, WhonetError) as err:
            self._state_unusable(path, f"cannot restore: {err}", now)
            return False
        except Exception as err:  # noqa: BLE001 - no state file may crash-loop the daemon
            self._state_unusable(path, f"cannot restore: {type(err).__name__}: {err}", now)
            return False
        gone = car.changed(data.get("car"), self.fingerprint)
        if gone:
            self.pipeline.reset_calibration(yaw_scale=True)
            LOG.warning(
                "state %s was saved with another %s: its calibration is dropped, its position kept",
                path,
                " and ".join(
                    {"vehicle": "[vehicle]", "mapping": "wheel/yaw mapping"}.get(k, k) for k in gone
                ),
            )
        LOG.info("state restored from %s (saved %.0f s ago)", path, data["age_s"])
        return True

    def _state_unusable(self, path: Path, reason: str, now: float) -> None:
        """Set a state file aside and start afresh: a pipeline built anew, nothing restored."""
        state.set_aside(path, reason, now)
        self.state_set_aside += 1
        self.pipeline = build_pipeline(
            self.config,
            decoder=self.pipeline.decoder,
            corrector=self.pipeline.corrector,
            outages=self.options.outages,
            origin_unix=self.pipeline.origin_unix,
        )

    def _state_data(self) -> dict[str, Any] | None:
        """What to save: the pipeline's snapshot and calibration; None if nothing new."""
        snap = self.pipeline.snapshot()
        if snap is None or self.pipeline.decoder.counters.frames == self._frames_at_save:
            return None
        return {
            STATE_KEY: snap,
            "calibration": self.pipeline.filter.calibration(),
            "release": __version__,
            "car": self.fingerprint,
        }

    async def save_state(self, path: Path) -> bool:
        """Save the state atomically, in a thread (the loop never waits on fsync), if it is new."""
        data = self._state_data()
        if data is None:
            return False
        frames = self.pipeline.decoder.counters.frames
        try:
            await asyncio.to_thread(state.save_state, path, data, now_unix=self.clock())
        except StateError as err:
            self.state_errors += 1
            self._rlog.error("state", "%s", err)
            return False
        self._frames_at_save = frames
        self.state_saves += 1
        return True

    def _save_in_background(self, path: Path) -> None:
        """Start a save unless one is still running."""
        if self._save_task is None or self._save_task.done():
            self._save_task = asyncio.create_task(self.save_state(path), name="save")

    # --- lifecycle ---------------------------------------------------------------------

    async def run(self, stop: asyncio.Event) -> None:
        """Run until ``stop`` is set, then stop gracefully (save state, close, STOPPING=1).

        :raises WhonetError: for setup faults found before READY=1 (bad interface name,
            state directory, socket path); runtime faults are counted and survived.
        """
        self.started_unix = self.clock()
        self.started_mono = self.monotonic()
        self.pipeline.origin_unix = self.started_unix
        state_path = self.state_path()
        if state_path is not None:
            state.prepare_state_dir(state_path)
            self.restored = self.restore_state(state_path)
        tasks: list[asyncio.Task[None]] = []
        if self._recorder is not None:
            self.recorder = RecordingThread(self._recorder)
        try:
            await self._start_outputs()
            await self.bus.open()
            tasks.append(asyncio.create_task(self.bus.run(stop), name="bus"))
            if self.gnss is not None:
                tasks.append(asyncio.create_task(self.gnss.run(self._on_gnss, stop), name="gnss"))
            notify.ready(self.env)
            self.ready.set()
            notify.status(self.status_line(), self.env)
            LOG.info("whonetd %s: running (%s)", __version__, self.bus.label)
            tasks.append(asyncio.create_task(self._ticker(stop, state_path), name="tick"))
            await self._until_stop_or_failure(stop, tasks)
        finally:
            notify.stopping(self.env)
            stop.set()
            for task in tasks:
                if task.get_name() == "tick":
                    task.cancel()
            results = await asyncio.gather(*tasks, return_exceptions=True)
            if self._save_task is not None:
                await asyncio.gather(self._save_task, return_exceptions=True)
            if state_path is not None:
                await self.save_state(state_path)
            await self._close_outputs()
            if self.recorder is not None:
                await asyncio.to_thread(self.recorder.close)
        for result in results:
            if isinstance(result, BaseException) and not isinstance(result, asyncio.CancelledError):
                raise result

    async def _until_stop_or_failure(
        self, stop: asyncio.Event, tasks: list[asyncio.Task[None]]
    ) -> None:
        """Wait for ``stop``, or for a task to end on its own (a bug: re-raised by run)."""
        stopped = asyncio.ensure_future(stop.wait())
        try:
            await asyncio.wait({stopped, *tasks}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stopped.cancel()

    async def _ticker(self, stop: asyncio.Event, state_path: Path | None) -> None:
        """Every 1/rate_hz: advance, ping the watchdog, save state and STATUS= when due."""
        watchdog = notify.Watchdog(self.env)
        period = 1.0 / self.config.output.rate_hz
        last_save = last_status = self.monotonic()
        while not stop.is_set():
            self.tick()
            now = self.monotonic()
            watchdog.tick(now)
            if state_path is not None and now - last_save >= self.options.save_interval_s:
                last_save = now
                self._save_in_background(state_path)
            if now - last_status >= self.options.status_interval_s:
                last_status = now
                notify.status(self.status_line(), self.env)
            await asyncio.sleep(period)

    async def _start_outputs(self) -> None:
        """The JSONL sink and the socket server (whose bind errors are setup errors)."""
        if self.options.output_jsonl:
            self.jsonl = JsonlSink(self.options.output_jsonl)
            self.publisher.sinks.append(self.jsonl)
        if self.options.socket is None and self.options.tcp is None:
            LOG.warning("no [output] socket or tcp configured: fixes go nowhere but JSONL")
            return
        from whonetd.shell.server import FixServer

        self.server = FixServer(
            unix_path=self.options.socket,
            tcp=self.options.tcp,
            status=self.status,
            release=__version__,
            max_clients=self.config.output.max_clients,
        )
        self.server.add_command(
            "CALIBRATION", calibration_command(self.reset_calibration, self.server, self.status)
        )
        await self.server.start()
        self.publisher.sinks.append(self.server)

    async def _close_outputs(self) -> None:
        """Close the server (removing its socket) and flush the JSONL sink."""
        if self.server is not None:
            await self.server.close()
            self.server = None
        if self.jsonl is not None:
            self.publisher.close(self.jsonl)
            self.jsonl = None


def options_from_args(
    config: Config, args: argparse.Namespace, outages: tuple[Outage, ...]
) -> DaemonOptions:
    """DaemonOptions from the command line: ``--socket`` overrides ``[output].socket``."""
    from whonetd.shell.server import serve_default_socket

    flag = getattr(args, "socket", None)  # a path, "" for --socket alone, None without it
    socket_path = Path(flag) if flag else serve_default_socket(config.output.socket)
    return DaemonOptions(
        outages=outages,
        socket=socket_path,
        tcp=config.output.tcp,
        output_jsonl=getattr(args, "output_jsonl", None),
        state_path=config.state,
    )


def run_live(config: Config, args: argparse.Namespace, outages: tuple[Outage, ...]) -> int:
    """The ``whonetd`` live entry: run until SIGTERM, SIGINT or SIGHUP, then exit 0.

    :raises WhonetError: for setup faults (the command line prints one line, exit 2).
    """
    daemon = Daemon(config, options_from_args(config, args, outages))

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for signum in STOP_SIGNALS:
            loop.add_signal_handler(signum, stop.set)
        try:
            await daemon.run(stop)
        finally:
            for signum in STOP_SIGNALS:
                with contextlib.suppress(ValueError, RuntimeError):
                    loop.remove_signal_handler(signum)

    asyncio.run(main())
    return 0
