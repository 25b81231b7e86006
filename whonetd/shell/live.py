"""The live CAN bus as a frame source: python-can in a reader thread, frames handed to asyncio.

python-can's split is kept: the bus (``can.Bus(interface=..., channel=..., can_filters=...)``)
delivers only the mapped IDs (in hardware or the kernel where the interface can, in
python-can's software filter otherwise), stamped by the bus itself (socketcan: the kernel's
realtime receive stamp, the same clock as :func:`time.time`). A bus with a file descriptor
to watch (socketcan's socket, slcan's serial line: ``bus.fileno()``) is read in the event
loop itself (``add_reader``, then ``recv(0)`` until nothing is ready), so a frame reaches
``on_frame`` without a hand-over between threads. Any other bus gets one reader thread that
blocks in ``bus.recv(timeout)`` and appends frames to a bounded queue; the event loop is
woken once per batch (``call_soon_threadsafe``) and hands each frame to ``on_frame`` in its
own thread, oldest first. A full queue drops the frame and counts it: the reader never
blocks.

Faults are survived: an error frame or a recv error is counted; an interface that goes away
(ENODEV, ENETDOWN, a closed bus) turns the state to ``"down"``, the bus is shut down and
reopened with capped exponential backoff, as is an interface that is absent at start (the car
may bring can0 up later). Only a bus that can never work, an interface name python-can does
not know or whose driver is not installed, is a :class:`~whonetd.errors.ConfigError`.

We do not use :class:`can.Notifier`: with an event loop it lets its thread die on the first
recv error, and without one it spins on a vanished interface; the thread here is the same
idea with the fault handling a daemon needs.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import threading
import traceback
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Final

import can
from can import Message

from whonetd.config import CanConfig
from whonetd.errors import ConfigError
from whonetd.shell.backoff import BACKOFF_INITIAL_S, BACKOFF_MAX_S, Backoff
from whonetd.shell.ratelimit import RateLimitedLogger

LOG = logging.getLogger(__name__)

STANDARD_MASK: Final = 0x7FF
EXTENDED_MASK: Final = 0x1FFFFFFF
RECV_TIMEOUT_S: Final = 0.2  # s, how long the reader blocks before looking at its stop flag
QUEUE_FRAMES: Final = 20000  # frames waiting for the loop before new ones are dropped
#: Consecutive recv errors without a frame after which the bus is treated as gone (s of
#: errors at ERROR_PAUSE_S each): a driver that keeps failing is reopened, not polled.
MAX_CONSECUTIVE_ERRORS: Final = 50
ERROR_PAUSE_S: Final = 0.02  # s, pause after a recv error so a failing driver cannot spin
#: Frames read per wake of the loop reader: a flood cannot keep the loop from its other work.
FRAMES_PER_WAKE: Final = 500
#: errno values that mean the interface is gone or down, not a passing bus error.
GONE_ERRNOS: Final = frozenset(
    {errno.ENODEV, errno.ENETDOWN, errno.ENXIO, errno.EBADF, errno.ENETUNREACH, errno.EPIPE}
)

BusFactory = Callable[[], can.BusABC]
OnFrame = Callable[[Message], None]

STATE_CONNECTING: Final = "connecting"
STATE_UP: Final = "up"
STATE_DOWN: Final = "down"


def bus_filters(frame_ids: Iterable[tuple[int, bool]]) -> list[dict[str, Any]]:
    """python-can ``can_filters`` passing exactly the given (arbitration ID, extended) frames."""
    return [
        {
            "can_id": frame_id,
            "can_mask": EXTENDED_MASK if extended else STANDARD_MASK,
            "extended": extended,
        }
        for frame_id, extended in sorted(set(frame_ids))
    ]


def bus_factory(
    config: CanConfig, frame_ids: Iterable[tuple[int, bool]], *, fd: bool = False
) -> BusFactory:
    """A factory opening the configured bus with filters for ``frame_ids`` (called per
    attempt), with ``fd`` receiving CAN FD frames too (python-can's ``fd``: SocketCAN
    delivers only classic frames without it). Classic buses are opened without the flag,
    which some interfaces take as a request for FD bit timing."""
    filters = bus_filters(frame_ids)
    kwargs: dict[str, Any] = {
        "interface": config.interface,
        "channel": config.channel,
        "can_filters": filters,
    }
    if config.bitrate is not None:
        kwargs["bitrate"] = config.bitrate
    if fd:
        kwargs["fd"] = True

    def open_bus() -> can.BusABC:
        """Open the bus; python-can's exceptions pass through."""
        return can.Bus(**kwargs)

    return open_bus


def _fileno(bus: can.BusABC) -> int | None:
    """The bus's file descriptor for the event loop to watch, or None (read in a thread)."""
    try:
        fd = bus.fileno()
    except Exception:  # noqa: BLE001 - NotImplementedError, or a driver's own refusal
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None


def _errno_of(err: BaseException) -> int | None:
    """The errno an OSError or a python-can error carries (CanError.error_code), if any."""
    if isinstance(err, OSError):
        return err.errno
    code = getattr(err, "error_code", None)
    if isinstance(code, int):
        return code
    cause = err.__cause__ or err.__context__
    return cause.errno if isinstance(cause, OSError) else None


def interface_gone(err: BaseException) -> bool:
    """Whether a recv error means the interface went away (reopen) rather than a bus error."""
    if _errno_of(err) in GONE_ERRNOS:
        return True
    return isinstance(err, can.CanOperationError) and "closed bus" in str(err)


@dataclass
class BusCounters:
    """What the live bus did, for ``?STATUS;`` and the logs."""

    frames: int = 0  # frames handed to the loop
    error_frames: int = 0  # error frames reported by the bus (not passed on)
    recv_errors: int = 0  # exceptions from recv that did not end the session
    dropped: int = 0  # frames dropped because the loop fell behind (queue full)
    opens: int = 0  # successful opens
    open_failures: int = 0  # attempts to open that failed (absent interface, driver error)
    losses: int = 0  # sessions ended by the interface going away
    handler_errors: int = 0  # frames whose handler raised (a bug): logged, counted, survived


class _Session:
    """One open bus and its reader thread; frames go to a deque the loop drains."""

    def __init__(self, owner: LiveBus, bus: can.BusABC, loop: asyncio.AbstractEventLoop) -> None:
        self.owner = owner
        self.bus = bus
        self.loop = loop
        self.stopping = threading.Event()
        self.lost = asyncio.Event()
        self.lost_reason = ""
        self.thread = threading.Thread(
            target=self._read, name=f"whonetd-can {bus.channel_info}", daemon=True
        )
        self.fd: int | None = None  # watched by the event loop instead of a thread
        self.consecutive_errors = 0  # recv errors since the last frame, either reader

    def start(self) -> None:
        """Read in the event loop when the bus has a descriptor to watch, else in the thread."""
        fd = _fileno(self.bus)
        if fd is None:
            self.thread.start()
            return
        self.fd = fd
        self.loop.add_reader(fd, self._readable)

    def stop_watching(self) -> None:
        """Event loop: stop reading the descriptor (before the bus is shut down)."""
        if self.fd is not None:
            self.loop.remove_reader(self.fd)
            self.fd = None

    def _readable(self) -> None:
        """Event loop: the frames the bus has ready (at most FRAMES_PER_WAKE), to on_frame."""
        owner = self.owner
        for _ in range(FRAMES_PER_WAKE):
            try:
                msg = self.bus.recv(0.0)
            except Exception as err:  # noqa: BLE001 - a driver fault is counted, never fatal
                self._loop_error(err)
                break
            if msg is None:
                break
            self.consecutive_errors = 0
            if msg.is_error_frame:
                self._error_frame()
                continue
            owner.take(msg)
            owner.deliver()  # now, not after the rest of the burst: it may close a fix

    def _error_frame(self) -> None:
        """An error frame from the bus: counted and logged (rate-limited), never delivered."""
        owner = self.owner
        owner.counters.error_frames += 1
        owner.rlog.warning(
            "error_frame",
            "CAN %s: error frame (%d so far)",
            owner.label,
            owner.counters.error_frames,
        )

    def _recv_failed(self, err: Exception) -> bool:
        """A recv error, either reader's: True when it means the interface is gone (too many
        in a row, or an errno that says so); else counted and logged (rate-limited)."""
        owner = self.owner
        self.consecutive_errors += 1
        if interface_gone(err) or self.consecutive_errors >= MAX_CONSECUTIVE_ERRORS:
            return True
        owner.counters.recv_errors += 1
        owner.rlog.warning(
            "recv",
            "CAN %s: receive error: %s (%d so far)",
            owner.label,
            err,
            owner.counters.recv_errors,
        )
        return False

    def _loop_error(self, err: Exception) -> None:
        """A recv error in the loop reader: a pause before reading again, or the bus is lost."""
        self.stop_watching()
        if self._recv_failed(err):
            self.lost_reason = f"{err}"
            self.lost.set()
            return
        self.loop.call_later(ERROR_PAUSE_S, self._rearm)

    def _rearm(self) -> None:
        """Watch the descriptor again after an error pause, unless the session has ended."""
        if not self.stopping.is_set() and not self.lost.is_set() and self.fd is None:
            self.start()

    def _read(self) -> None:
        """Reader thread: recv until stopped or the interface goes away."""
        owner = self.owner
        while not self.stopping.is_set():
            try:
                msg = self.bus.recv(owner.recv_timeout_s)
            except Exception as err:  # noqa: BLE001 - a driver fault is counted, never fatal
                if self._recv_failed(err):
                    self._lose(f"{err}")
                    return
                self.stopping.wait(ERROR_PAUSE_S)
                continue
            if msg is None:
                continue
            self.consecutive_errors = 0
            if msg.is_error_frame:
                self._error_frame()
                continue
            owner.enqueue(msg)

    def _lose(self, reason: str) -> None:
        """The interface went away: tell the loop (the reader thread ends)."""
        self.lost_reason = reason
        with contextlib.suppress(RuntimeError):  # loop already closed at shutdown
            self.loop.call_soon_threadsafe(self.lost.set)


class LiveBus:
    """The live bus: opens it, reads it in a thread, delivers frames to ``on_frame`` in the loop.

    :param factory: opens the bus (see :func:`bus_factory`); called again for each reconnect.
    :param on_frame: called in the event loop's thread for every frame, oldest first; it
        must not block. An exception from it is a bug: logged (rate-limited), counted in
        ``counters.handler_errors``, and the next frame is delivered as usual.
    :param label: how logs name the bus (e.g. ``"socketcan can0"``).
    :param setup_label: how a setup error names its source (config file and key).
    :param queue_frames: frames that may wait for the loop before new ones are dropped.

    ``state`` is ``"connecting"`` before and during an attempt to open, ``"up"`` while
    open, ``"down"`` after a failed attempt or a loss until the next attempt.
    """

    def __init__(
        self,
        factory: BusFactory,
        on_frame: OnFrame,
        *,
        label: str = "bus",
        setup_label: str = "[can] interface",
        queue_frames: int = QUEUE_FRAMES,
        recv_timeout_s: float = RECV_TIMEOUT_S,
        backoff_initial_s: float = BACKOFF_INITIAL_S,
        backoff_max_s: float = BACKOFF_MAX_S,
    ) -> None:
        """Nothing is opened until :meth:`open` or :meth:`run`."""
        self.factory = factory
        self.on_frame = on_frame
        self.label = label
        self.setup_label = setup_label
        self.queue_frames = queue_frames
        self.recv_timeout_s = recv_timeout_s
        self.backoff = Backoff(backoff_initial_s, backoff_max_s)
        self.state = STATE_CONNECTING
        self.counters = BusCounters()
        self.rlog = RateLimitedLogger(LOG)
        self._queue: deque[Message] = deque()
        self._wake_pending = False
        self._wake_lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._session: _Session | None = None
        self._fresh_session = False
        self._retry = False  # the last attempt failed or the bus was lost: back off first

    # --- frames from the reader thread -----------------------------------------------

    def take(self, msg: Message) -> None:
        """Event loop: queue a frame read in the loop itself, for the next :meth:`deliver`."""
        self._queue.append(msg)

    def enqueue(self, msg: Message) -> None:
        """Reader thread: queue a frame and wake the loop once per batch; drop when full."""
        if len(self._queue) >= self.queue_frames:
            self.counters.dropped += 1
            self.rlog.warning(
                "dropped",
                "CAN %s: loop behind, frame dropped (%d so far)",
                self.label,
                self.counters.dropped,
            )
            return
        self._queue.append(msg)
        with self._wake_lock:
            if self._wake_pending:
                return
            self._wake_pending = True
        loop = self._loop
        if loop is not None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self.deliver)

    def deliver(self) -> None:
        """Event loop: hand every frame read so far to ``on_frame`` (before advancing time)."""
        with self._wake_lock:
            self._wake_pending = False
        queue = self._queue
        if queue and self._fresh_session:
            self._fresh_session = False
            self.backoff.reset()
        while queue:
            msg = queue.popleft()
            self.counters.frames += 1
            try:
                self.on_frame(msg)
            except Exception:  # noqa: BLE001 - one bad frame must not stop the car's positions
                self.counters.handler_errors += 1
                self.rlog.error(
                    "handler",
                    "CAN %s: frame handler failed (%d so far): %s",
                    self.label,
                    self.counters.handler_errors,
                    traceback.format_exc(),
                )

    # --- lifecycle ---------------------------------------------------------------------

    async def open(self) -> bool:
        """One attempt to open the bus and start reading; False (counted, logged) on failure.

        :raises ConfigError: when python-can does not know the interface or lacks its
            driver (CanInterfaceNotImplementedError): retrying cannot help.
        """
        self._loop = asyncio.get_running_loop()
        self.state = STATE_CONNECTING
        try:
            bus = await asyncio.to_thread(self.factory)
        except can.CanInterfaceNotImplementedError as err:
            self.state = STATE_DOWN
            raise ConfigError(f"{self.setup_label}: {err}") from None
        except Exception as err:  # noqa: BLE001 - any driver fault while opening is retried
            self.state = STATE_DOWN
            self._retry = True
            self.counters.open_failures += 1
            self.rlog.warning(
                "open",
                "CAN %s: cannot open: %s; retrying (%d failures so far)",
                self.label,
                err,
                self.counters.open_failures,
            )
            return False
        self.counters.opens += 1
        self._retry = False
        self._session = _Session(self, bus, self._loop)
        self._fresh_session = True
        self.state = STATE_UP
        self._session.start()
        LOG.info("CAN %s: open (%s)", self.label, bus.channel_info)
        return True

    async def run(self, stop: asyncio.Event) -> None:
        """Keep the bus open until ``stop`` is set: reopen with backoff after failures and losses.

        :raises ConfigError: as :meth:`open`.
        """
        stopped = asyncio.ensure_future(stop.wait())
        try:
            while not stop.is_set():
                if self._session is None:
                    if self._retry:
                        await _wait(stopped, self.backoff.next())
                        if stop.is_set():
                            break
                    if not await self.open():
                        continue
                session = self._session
                assert session is not None
                lost = asyncio.ensure_future(session.lost.wait())
                try:
                    await asyncio.wait({stopped, lost}, return_when=asyncio.FIRST_COMPLETED)
                finally:
                    lost.cancel()
                await self._close()
                if session.lost.is_set() and not stop.is_set():
                    self.counters.losses += 1
                    self.state = STATE_DOWN
                    self._retry = True
                    self.rlog.warning(
                        "lost",
                        "CAN %s: interface lost (%s); reconnecting",
                        self.label,
                        session.lost_reason,
                    )
        finally:
            stopped.cancel()
            await self._close()
            self.state = STATE_DOWN

    async def _close(self) -> None:
        """Stop the reader thread, shut the bus down, deliver what was already read."""
        session, self._session = self._session, None
        if session is None:
            return
        session.stopping.set()
        session.stop_watching()
        if session.thread.is_alive():
            await asyncio.to_thread(session.thread.join)
        with contextlib.suppress(Exception):
            session.bus.shutdown()
        self.deliver()


async def _wait(stopped: asyncio.Future[Any], delay_s: float) -> None:
    """Sleep ``delay_s`` seconds or until the stop future completes."""
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(asyncio.shield(stopped), delay_s)
