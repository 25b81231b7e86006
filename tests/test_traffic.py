"""whonet-sim --bus-traffic: a realistic bus around the drive, and a replay it leaves alone."""

from __future__ import annotations

import json

import numpy as np

from whonetd.run.cli import main as whonetd_main
from whonetd.shell.replay import LogFrames
from whonetd.sim import simulate
from whonetd.sim.cli import main as sim_main
from whonetd.sim.traffic import with_bus_traffic


def test_traffic_fills_the_bus_and_leaves_the_drive_frames_as_they_were():
    drive = simulate("town", 30.0, 2)
    bus = with_bus_traffic(drive.frames, 2000.0, 2)
    assert bus.dlc is not None
    rate = len(bus) / float(bus.t_s[-1])
    assert 1800 < rate < 2200
    own = np.isin(bus.ids, np.unique(drive.frames.ids))
    assert own.sum() == len(drive.frames)  # no other frame takes a mapped ID
    assert np.array_equal(bus.t_s[own], drive.frames.t_s)
    assert np.array_equal(bus.data[own], drive.frames.data)
    assert 0.03 < own.mean() < 0.12  # the mapped frames are a small share
    assert len(set(np.unique(bus.dlc[~own]).tolist())) >= 4 and 8 in bus.dlc
    assert np.all(np.diff(bus.t_s) >= 0)
    again = with_bus_traffic(drive.frames, 2000.0, 2)
    assert np.array_equal(again.ids, bus.ids) and np.array_equal(again.data, bus.data)


def test_a_replay_gives_the_same_fixes_with_or_without_the_other_traffic(tmp_path, capsys):
    plain, busy = tmp_path / "plain.asc", tmp_path / "busy.asc"
    base = ["--scenario", "town", "--duration", "20", "--seed", "3"]
    assert sim_main([*base, "-o", str(plain)]) == 0
    assert sim_main([*base, "--bus-traffic", "2000", "-o", str(busy)]) == 0
    reader = LogFrames(busy)
    frames = list(reader)
    assert reader.damaged == 0 and len(frames) > 30_000
    assert len({m.dlc for m in frames}) >= 4
    fixes = {}
    for log in (plain, busy):
        out = tmp_path / f"{log.stem}.jsonl"
        argv = ["--replay", str(log), "--fast", "--model", "none", "--output-jsonl", str(out)]
        assert whonetd_main(argv) == 0
        fixes[log.stem] = [json.loads(line) for line in out.read_text().splitlines()]
    err = capsys.readouterr().err
    assert f"{len(frames)} frames (0 damaged, 0 undecodable)" in err
    assert len(fixes["busy"]) >= len(fixes["plain"]) > 150
    assert fixes["busy"][: len(fixes["plain"])] == fixes["plain"]


def test_bus_traffic_must_be_positive(tmp_path, capsys):
    argv = ["--scenario", "town", "--duration", "5", "-o", str(tmp_path / "x.asc")]
    assert sim_main([*argv, "--bus-traffic", "-5"]) == 2
    assert capsys.readouterr().err == "whonet-sim: --bus-traffic must be positive\n"
