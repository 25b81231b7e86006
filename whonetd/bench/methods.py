"""How each figure is measured, in words, for the JSON next to the numbers."""

from __future__ import annotations

from typing import Final

REPLAY: Final = (
    "Whole processes on the same log file, repetitions interleaved (whonetd, bare, whonetd, "
    "bare, ...), median wall time from start to exit (interpreter start and imports "
    "included): `whonetd --replay LOG --fast --model M --output-jsonl /dev/null` against "
    "`python -m whonetd.bench.bare replay LOG DBC...` (python-can LogReader, cantools "
    "decode_message of every frame the DBCs know). frames/s = frames in the log / wall s. "
    "whonetd's RSS is read from /proc/PID/status every 0.25 s while it replays."
)
LIVE: Final = (
    "The bench writes the log's whole bus as slcan lines to a pseudo-terminal at recorded "
    "pace. whonetd's live Daemon runs in its own process with [can] interface = slcan on "
    "that terminal (python-can's software filter passes the mapped IDs), serving its real "
    "Unix socket to the bench as a ?WATCH client. Then the same feed goes to a bare "
    "python-can slcan recv() loop with the same can_filters on a fresh terminal. CPU = "
    "getrusage of the daemon-side (or bare) process, all threads, from 1 s of log to the "
    "last frame, over wall time: % of one core. On a busy machine that is capped by the "
    "share of a core the scheduler grants (the process falls behind the feed), so the CPU "
    "time per bus frame offered in that span, times the log's frame rate, is given too "
    "(cpu_percent_of_core_at_log_rate): the share of a core the recorded pace needs. "
    "Latency = the server's "
    "write of a fix's TPV to the client socket (its write hook) minus the arrival of the "
    "frame that closed the fix's interval (its timestamp: python-can's slcan stamps a frame "
    "with time.time() as it reads it), fixes from 1 s of log on; fixes the tick emits in a "
    "silence have no closing frame and no latency. The bare loop's receive latency = its "
    "recv() return minus the bench's write of that frame to the terminal. RSS = VmRSS of the "
    "daemon-side process at 1 s of log (start), halfway, and at the last frame (end)."
)
IN_MEMORY: Final = (
    "Frames pre-read into memory (full parse); each round runs every contender once over all "
    "frames, after gc.collect(); medians over the rounds. pipeline = a fresh Pipeline.feed "
    "of every frame plus Fix.tpv() of every fix; peer = cantools decode_message of every "
    "frame; decoder = whonetd's Decoder.decode alone."
)
SOAK: Final = (
    "One hour of simulated drive (its own frames only) replayed --fast as its own process; "
    "VmRSS read every 0.25 s; start at a tenth of the run, middle, end."
)
FILTER_COST: Final = (
    "The pipeline runs over the in-memory frames once with its filter bank's calls recorded "
    "(predict, coast, displace, update_position, update_course, update_speed, with their "
    "arguments). Those calls are then replayed into a fresh FilterBank and a fresh single "
    "first-order Filter, interleaved, best of the profile's rounds; the wall time of each "
    "replay over the number of GNSS position fixes is the cost per fix (all of the filter's "
    "work, odometry steps included)."
)
