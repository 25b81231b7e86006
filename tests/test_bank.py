"""The filter bank: the fixes choose between a rough and a smooth receiver model.

Short fixed-seed drives of ``test_fusion``'s synthetic car. The rough receiver is that file's
(3 m first-order Gauss-Markov, tau 60 s, plus 0.3 m white); the smooth one is the
simulator's consumer receiver (second order, 1-3 m wandering over minutes, decimetres from
second to second).
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from test_fusion import (
    ANTENNA_M,
    DT_S,
    GNSS_SIGMA_M,
    TRUE_SCALE,
    Drive,
    config,
    make_drive,
    run,
)

from whonetd.core.bank import FilterBank
from whonetd.core.fusion import Filter, UpdateResult
from whonetd.sim.sensors import RECEIVERS, receiver_error


def smooth_receiver(drive: Drive, seed: int) -> Drive:
    """The same drive with the consumer receiver's error in place of the rough one's."""
    rx = dataclasses.replace(RECEIVERS["consumer"], period_s=DT_S)
    err = receiver_error(np.random.default_rng(seed), len(drive), rx).total_m
    fix_e = drive.east + ANTENNA_M * np.sin(drive.track) + err[0]
    fix_n = drive.north + ANTENNA_M * np.cos(drive.track) + err[1]
    return dataclasses.replace(drive, fix_e=fix_e, fix_n=fix_n, slow=err.T)


@pytest.mark.parametrize("seed", [31, 32, 33])
def test_a_rough_receiver_keeps_the_first_order_filter(seed):
    bank = FilterBank(config())
    _, _, results = run(bank, make_drive(180.0, seed), course=False)
    assert bank.receiver_order == 1 and bank.switches == 0
    assert results[UpdateResult.REJECTED] == 0


@pytest.mark.parametrize("seed", [32, 34, 35])
def test_the_rough_model_takes_a_receiver_to_be_further_off_than_its_claim(seed):
    """The rough receiver (3 m) claims 2 m, as multipath is not in HDOP: with 40 s of fixes
    and a 40 s outage, the bank's rough filter (1.5x the claimed sigma, the same wander from
    fix to fix) keeps at most 10 % of fixes beyond eph, and eph under 4x the error; a
    first-order filter that takes the claim as it comes leaves more than 10 % beyond."""
    drive = make_drive(80.0, seed)
    beyond = {}
    for name, flt in (("bank", FilterBank(config())), ("single", Filter(config()))):
        err, eph = [], []
        for j in range(len(drive)):
            flt.predict(drive.ds[j], drive.dpsi[j], DT_S, gyro=True)
            if drive.t(j) < 40.0:
                flt.update_position(drive.fix_e[j], drive.fix_n[j], 2.0)
            err.append(math.hypot(flt.east_m - drive.east[j], flt.north_m - drive.north[j]))
            eph.append(flt.eph_m())
        beyond[name] = float(np.mean(np.array(err[10:]) > np.array(eph[10:])))
        if name == "bank":
            assert flt.receiver_order == 1
            assert np.median(eph[10:]) < 4.0 * np.median(err[10:])
    assert beyond["bank"] <= 0.1 < beyond["single"]


@pytest.mark.parametrize("seed", [31, 32, 33])
def test_a_smooth_receiver_elects_the_second_order_filter_within_seconds(seed):
    drive = smooth_receiver(make_drive(60.0, seed), seed)
    bank = FilterBank(config())
    run(bank, drive, stop=round(15.0 / DT_S), course=False)
    assert bank.receiver_order == 2
    run(bank, drive, start=round(15.0 / DT_S), course=False)
    assert bank.receiver_order == 2 and bank.switches == 1
    leader = bank.members[1]
    assert (bank.east_m, bank.north_m, bank.eph_m()) == (
        leader.east_m,
        leader.north_m,
        leader.eph_m(),
    )
    assert bank.calibration()["receiver_order"] == 2


def test_the_smooth_filter_is_the_more_certain_and_still_honest_on_a_smooth_receiver():
    """Its yaw-rate bias sigma after 30 s of fixes is below the rough filter's, and the
    dead reckoning of the next 40 s stays within its eph."""
    drive = smooth_receiver(make_drive(70.0, 34), 34)
    bank = FilterBank(config())
    err, eph, _ = run(bank, drive, gnss_until_s=30.0, course=False)
    rough, smooth = (math.sqrt(f.P[4, 4]) for f in bank.members)
    assert bank.receiver_order == 2 and smooth < 0.8 * rough
    assert np.all(err <= eph)


def test_restore_gives_every_filter_the_snapshot_and_the_rough_one_the_lead():
    drive = smooth_receiver(make_drive(40.0, 35), 35)
    bank = FilterBank(config())
    run(bank, drive, course=False)
    assert bank.receiver_order == 2
    snap = json.loads(json.dumps(bank.snapshot()))
    restored = FilterBank(config())
    restored.restore(snap, off_s=10.0)
    assert restored.receiver_order == 1 and not restored.scores.any()
    for f in restored.members + restored.scorers:
        assert (f.east_m, f.north_m, f.wheel_scale) == (bank.east_m, bank.north_m, bank.wheel_scale)
    rate = slice(8, 10)
    assert not restored.members[0].P[rate].any() and restored.members[1].P[rate, rate].all()


def test_the_scores_forget_so_a_receiver_that_turns_rough_is_followed():
    """After two minutes of the smooth receiver, two minutes of the rough one hand the lead
    back to the first-order filter."""
    smooth = smooth_receiver(make_drive(240.0, 36), 36)
    rough = make_drive(240.0, 36)
    half = round(120.0 / DT_S)
    mixed = dataclasses.replace(
        smooth,
        fix_e=np.concatenate([smooth.fix_e[:half], rough.fix_e[half:]]),
        fix_n=np.concatenate([smooth.fix_n[:half], rough.fix_n[half:]]),
    )
    bank = FilterBank(config())
    run(bank, mixed, stop=half, course=False)
    assert bank.receiver_order == 2
    run(bank, mixed, start=half, course=False)
    assert bank.receiver_order == 1 and bank.switches == 2


def test_the_members_split_a_step_in_the_fixes_and_the_scoring_twins_do_not():
    """A step in the fixes is split by the published filters (counted for ``?STATUS;``);
    the twins reject until they re-initialise, so no model hides its misses from its score."""
    drive = make_drive(60.0, 37)
    bank = FilterBank(config())
    run(bank, drive, stop=300, course=False)
    moved = dataclasses.replace(drive, fix_e=drive.fix_e + 6.0)
    _, _, results = run(bank, moved, start=300, course=False)
    assert results[UpdateResult.INITIALISED] == 1
    assert bank.steps_absorbed == 1 and all(f.steps_absorbed == 1 for f in bank.members)
    assert not any(f.steps_absorbed for f in bank.scorers)


def test_only_the_first_order_member_splits_a_jump_inside_the_gate():
    """A 2 m reflection passes the first-order filter's gate beyond its 99 % point: that
    member splits it as it fuses it (counted for ``?STATUS;``). The smooth model has no
    room for a jump (its scores answer it), and the twins fuse what comes as it comes."""
    drive = make_drive(60.0, 37)
    bank = FilterBank(config())
    run(bank, drive, stop=300, course=False)
    run(bank, dataclasses.replace(drive, fix_e=drive.fix_e + 2.0), start=300, course=False)
    assert bank.jumps_absorbed == 1
    assert [f.jumps_absorbed for f in bank.members] == [1, 0]
    assert not any(f.jumps_absorbed for f in bank.scorers)


def test_both_receiver_orders_calibrate_a_constant_scale_without_bias():
    """On drives with one constant wheel scale and the consumer receiver, neither order's
    scale errs to one side: what the simulated corpora show (the second order's distance
    short by 0.06 % more) is the speed- and load-dependent radius, not the model's bias."""
    errors = []
    for seed in (40, 41, 42, 43):
        bank = FilterBank(config())
        run(bank, smooth_receiver(make_drive(300.0, seed), seed), course=False)
        errors.append([f.wheel_scale / TRUE_SCALE - 1.0 for f in bank.members])
    e = np.array(errors)
    assert np.abs(e).max() < 1e-3 and np.abs(e.mean(axis=0)).max() < 3e-4


def test_a_1hz_receiver_has_every_fix_scored_and_a_10hz_one_a_fix_a_second():
    """Fixes once a second that land either side of a 0.1 s odometry step (0.9 and 1.1 s
    apart, as a 1 Hz receiver's against the wheel frames) are each scored: waiting for a full
    second after the last scored fix skipped every one that came early. A 10 Hz receiver's
    are scored once a second, the first at least a second after the last, as before."""
    drive = make_drive(40.0, 31)
    slow = FilterBank(config())
    fed = 0
    for j in range(len(drive)):
        slow.predict(drive.ds[j], drive.dpsi[j], DT_S, gyro=True)
        if j % 20 in (0, 9):  # fixes at 0.1, 1.0, 2.1, 3.0, ... s
            slow.update_position(drive.fix_e[j], drive.fix_n[j], GNSS_SIGMA_M)
            fed += 1
    assert fed >= 39 and slow.scored_fixes == fed
    fast = FilterBank(config())
    run(fast, drive, course=False)
    assert 39 <= fast.scored_fixes <= 40
