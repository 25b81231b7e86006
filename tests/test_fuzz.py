"""Fuzzing with hypothesis: frame decoding, the config loader, the state loader, the NMEA
parser and the socket request parser. No exception escapes, and the counters account for
every input. Bounded (``max_examples``) so the suite stays quick; no deadline, as the
machine is shared."""

from __future__ import annotations

import asyncio
import json
import math
import string
import tempfile
from pathlib import Path
from typing import Any

import can
from helpers import PACKAGED_CONFIG, REFERENCE_CONFIG, T0, write_config
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from whonetd.config import load_config, parse_config
from whonetd.core.nmea import COUNTERS, NmeaParser, checksum
from whonetd.core.pipeline import MAX_FILL_S, Pipeline
from whonetd.errors import ConfigError
from whonetd.run.app import build_pipeline
from whonetd.run.daemon import STATE_KEY, Daemon, DaemonOptions
from whonetd.shell import state
from whonetd.shell.loaders import load_decoder
from whonetd.shell.server import FixServer

FUZZ = settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
#: For examples that build a daemon each (a DBC load apiece).
FUZZ_SLOW = settings(FUZZ, max_examples=50)
CONFIG = load_config(PACKAGED_CONFIG).with_changes(model=None)
IDS = [0xB0, 0xB1, 0x3C0, 0x3C1, 0x123, 0x7FF]
REJECTS = [c for c in COUNTERS if c not in ("lines", "sentences", "fixes", "empty")]

# --- frame decoding -----------------------------------------------------------------------

frames = st.builds(
    lambda t, i, data, ext, err, rtr: can.Message(
        timestamp=T0 + t,
        arbitration_id=i,
        data=data,
        is_extended_id=ext,
        is_error_frame=err,
        is_remote_frame=rtr,
        check=False,
    ),
    st.floats(-1e3, 1e13, allow_nan=False) | st.just(math.nan) | st.just(math.inf),
    st.sampled_from(IDS),
    st.binary(max_size=64),
    st.booleans(),
    st.booleans(),
    st.booleans(),
)


@FUZZ
@given(st.lists(frames, max_size=60))
def test_any_frames_decode_without_an_exception_and_every_one_is_counted(
    msgs: list[can.Message],
) -> None:
    decoder = load_decoder(CONFIG)
    for msg in msgs:
        decoder.decode(msg)
    c = decoder.counters
    assert c.frames == len(msgs)
    assert c.unmapped + c.undecodable <= c.frames


@FUZZ
@given(st.lists(frames, max_size=60))
def test_any_frames_through_the_pipeline_are_counted_and_fixes_stay_finite(
    msgs: list[can.Message],
) -> None:
    """Non-finite stamps are dropped by the pipeline's owner; feed the finite ones."""
    p: Pipeline = build_pipeline(CONFIG)
    finite = [m for m in msgs if math.isfinite(m.timestamp)]
    fixes = [fix for msg in finite for fix in p.feed(msg)] + p.finish()
    assert p.decoder.counters.frames == len(finite)
    # A silence is filled up to MAX_FILL_S and no further: a jump never emits its whole gap.
    per_frame = round((MAX_FILL_S + 2.0) * CONFIG.output.rate_hz)
    assert len(fixes) <= per_frame * (len(finite) + 1)
    for fix in fixes:
        for value in (fix.lat, fix.lon, fix.eph_m):
            assert value is None or math.isfinite(value)


# --- config loader ------------------------------------------------------------------------

toml_scalars = (
    st.integers(-(10**12), 10**12).map(str)
    | st.floats(allow_nan=True, allow_infinity=True).map(
        lambda f: (
            "nan" if math.isnan(f) else ("inf" if f > 0 else "-inf") if math.isinf(f) else repr(f)
        )
    )
    | st.text(string.printable, max_size=12).map(json.dumps)
    | st.sampled_from(["true", "false", "[]", '["a", 1]', "{}"])
)
keys = st.sampled_from(
    ["rate_hz", "wheel_radius_m", "track_width_m", "antenna_forward_m", "socket", "max_clients",
     "source", "path", "bitrate", "dbc", "calibrate", "interface", "tcp", "nmea_baud", "bogus"]
)  # fmt: skip
tables = st.sampled_from(
    ["output", "vehicle", "gnss", "state", "model", "fusion", "units", "record", "nope"]
)


@FUZZ
@given(st.lists(st.tuples(tables, keys, toml_scalars), max_size=6))
def test_any_config_is_loaded_or_one_config_error(entries: list[tuple[str, str, str]]) -> None:
    extra = "".join(f"\n[{table}]\n{key} = {value}\n" for table, key, value in entries)
    base = REFERENCE_CONFIG.replace("@DBC@", str(PACKAGED_CONFIG.parent / "dbc" / "whonet.dbc"))
    text = base.replace('[model]\npath = "none"\n', "") + extra
    try:
        config = parse_config(text, PACKAGED_CONFIG)
    except ConfigError as err:
        assert str(err).startswith(str(PACKAGED_CONFIG)) and "\n" not in str(err)
        return
    assert 1 <= config.output.rate_hz <= 50
    assert math.isfinite(config.vehicle.antenna_forward_m)
    assert config.vehicle.wheel_radius_m > 0 and config.vehicle.track_width_m > 0


@FUZZ
@given(st.text(max_size=300))
def test_any_text_is_a_config_or_one_config_error(text: str) -> None:
    try:
        parse_config(text, PACKAGED_CONFIG)
    except ConfigError as err:
        assert "\n" not in str(err)


# --- state loader -------------------------------------------------------------------------

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**6), 10**6)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=8),
    lambda children: (
        st.lists(children, max_size=6)
        | st.dictionaries(
            st.sampled_from(["origin", "filter", "x", "P", "initialised", "heading_known", "v"]),
            children,
            max_size=6,
        )
    ),
    max_leaves=40,
)


@FUZZ
@given(st.binary(max_size=400))
def test_any_bytes_as_a_state_file_load_or_are_set_aside(raw: bytes) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "state.json"
        path.write_bytes(raw)
        data = state.load_state(path, T0, required=(STATE_KEY,))
        assert data is None or STATE_KEY in data
        left = sorted(p.name for p in Path(tmp).iterdir())
        assert left == ["state.json"] if data is not None else len(left) <= 1


def _daemon(tmp: Path) -> Daemon:
    config_path = write_config(
        tmp / "c.toml",
        REFERENCE_CONFIG.replace("[can]\n", '[can]\ninterface = "virtual"\n'),
    )
    config = load_config(config_path)
    return Daemon(config, DaemonOptions(state_path=tmp / "state.json"), clock=lambda: T0, env={})


@FUZZ_SLOW
@given(json_values)
def test_any_json_snapshot_restores_or_is_set_aside(snapshot: Any) -> None:
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        path = tmp / "state.json"
        state.save_state(path, {STATE_KEY: snapshot}, now_unix=T0)
        daemon = _daemon(tmp)
        restored = daemon.restore_state(path)
        assert restored == path.exists()
        if restored:
            frame = daemon.pipeline.frame
            assert frame is not None and math.isfinite(frame.lat0) and math.isfinite(frame.lon0)


# --- NMEA parser --------------------------------------------------------------------------

sentence_bodies = st.builds(
    lambda kind, fields: kind + "," + ",".join(fields),
    st.sampled_from(["GPGGA", "GNRMC", "GPGSA", "GPVTG", "GNGNS", "GPGSV", "XXX"]),
    st.lists(st.text("0123456789.-NSEWAVMK", max_size=11), max_size=16),
)
nmea_lines = (
    sentence_bodies.map(lambda body: f"${body}*{checksum(body):02X}")
    | sentence_bodies.map(lambda body: f"${body}")
    | st.text(max_size=120)
)


@FUZZ
@given(st.lists(nmea_lines, max_size=40))
def test_any_nmea_lines_are_parsed_or_counted_by_reason(lines: list[str]) -> None:
    parser = NmeaParser()
    fixes = [fix for i, line in enumerate(lines) if (fix := parser.feed(line, T0 + i)) is not None]
    c = parser.counters
    assert c["lines"] == len(lines)
    assert c["empty"] + c["sentences"] + sum(c[r] for r in REJECTS) >= len(lines)
    assert c["fixes"] == len(fixes)
    for fix in fixes:
        assert -90 <= fix.lat <= 90 and -180 <= fix.lon <= 180


# --- socket request parser ----------------------------------------------------------------

request_text = st.binary(max_size=300) | st.builds(
    lambda name, arg: f"?{name}{arg};".encode(),
    st.sampled_from(["WATCH", "POLL", "STATUS", "DEVICES", "FOO", ""]),  # VERSION ends a batch
    st.sampled_from(["", "=", "={}", '={"enable":true}', "=[" * 50, '={"json":1}'])
    | json_values.map(lambda v: "=" + json.dumps(v)),
)


def test_any_request_bytes_are_answered_and_counted(tmp_path: Path) -> None:
    """One server and one connection for every example; each batch of bytes is followed
    by ``?VERSION;`` and every reply before it is an answer or a counted ERROR."""

    @FUZZ
    @given(st.lists(request_text, min_size=1, max_size=4))
    def check(batch: list[bytes]) -> None:
        asyncio.run(_one_batch(tmp_path, batch))

    check()


async def _one_batch(tmp_path: Path, batch: list[bytes]) -> None:
    server = FixServer(unix_path=str(tmp_path / "f.sock"), tcp=None, status=dict, release="f")
    await server.start()
    try:
        reader, writer = await asyncio.open_unix_connection(str(tmp_path / "f.sock"))
        assert json.loads(await reader.readline())["class"] == "VERSION"
        payload = b"\n".join(line.replace(b"\n", b" ") for line in batch) + b"\n?VERSION;\n"
        writer.write(payload)
        await writer.drain()
        errors = 0
        while True:
            line = await asyncio.wait_for(reader.readline(), 10.0)
            if not line:  # only an oversized line closes a client, and the batch has none
                raise AssertionError(f"connection closed; {server.stats()}")
            reply = json.loads(line)
            if reply["class"] == "ERROR":
                errors += 1
            elif reply["class"] == "VERSION":
                break
        assert errors == server.bad_requests and server.internal_errors == 0
        writer.close()
    finally:
        await server.close()
