"""RTS-smoothed labels: closer to the true distance of each second than GNSS differences."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from whonetd.core.geodesy import WGS84
from whonetd.learn.labels import gnss_displacement
from whonetd.learn.smoothing import smoothed_displacement


@dataclass
class Seconds:
    """Stand-in for whonetd.learn.dataset.LogSeconds."""

    rear_rad: np.ndarray
    heading_deg: np.ndarray
    dpsi_rad: np.ndarray
    gnss_lat: np.ndarray
    gnss_lon: np.ndarray
    valid: np.ndarray
    contiguous: np.ndarray


def drive(seconds: int, seed: int) -> tuple[Seconds, np.ndarray]:
    """A gently curving drive with a 1 % large tyre and a wandering 2 m GNSS error."""
    rng = np.random.default_rng(seed)
    speed = np.clip(12.0 + np.cumsum(rng.normal(0.0, 0.3, seconds)), 0.0, 30.0)
    true = speed + rng.normal(0.0, 0.03, seconds) * (speed > 0)  # slip the wheels miss
    rear = speed / 0.30 / 1.01  # the tyre is 1 % larger than the nominal 0.30 m
    turn = np.radians(np.convolve(rng.normal(0.0, 2.0, seconds), np.ones(5) / 5, "same"))
    heading = np.degrees(np.cumsum(-turn) - turn / 2) % 360.0  # CCW turn lowers the track
    lat, lon = np.empty(seconds + 1), np.empty(seconds + 1)
    lat[0], lon[0] = 52.4, -1.5
    for i in range(seconds):
        lon[i + 1], lat[i + 1], _ = WGS84.fwd(lon[i], lat[i], heading[i], true[i])
    a = np.exp(-1.0 / 30.0)
    err = np.zeros((2, seconds + 1))
    for k in range(1, seconds + 1):
        err[:, k] = a * err[:, k - 1] + rng.normal(0.0, 2.0 * np.sqrt(1 - a * a), 2)
    err += rng.normal(0.0, 0.05, err.shape)
    lat += err[1] / 111_200.0
    lon += err[0] / (111_200.0 * np.cos(np.radians(52.4)))
    ones = np.ones(seconds, dtype=bool)
    return Seconds(rear, heading, turn, lat, lon, ones, ones), true


def test_smoothed_labels_are_closer_to_the_truth_than_gnss_differences():
    sec, true = drive(900, seed=3)
    rts = smoothed_displacement(sec, 0.30)
    gnss = gnss_displacement(sec.gnss_lat, sec.gnss_lon, sec.heading_deg, sec.dpsi_rad)
    ok = np.isfinite(rts) & np.isfinite(gnss)
    assert ok.sum() > 890
    e_rts, e_gnss = rts[ok] - true[ok], gnss[ok] - true[ok]
    assert np.mean(np.abs(e_rts)) < 0.5 * np.mean(np.abs(e_gnss))
    assert abs(np.mean(e_rts)) < 0.01  # no bias beyond a centimetre a second


def test_a_gap_leaves_the_second_after_it_without_a_label():
    sec, _ = drive(120, seed=4)
    sec.contiguous[60] = False
    sec.valid[80] = False
    rts = smoothed_displacement(sec, 0.30)
    assert np.isnan(rts[60]) and np.isnan(rts[80])
    assert np.isfinite(rts[61]) and np.isfinite(rts[79])
