"""Labels from a forward-backward (Rauch-Tung-Striebel) smoothed trajectory of a whole drive.

Per-second GNSS differences are noisier than the odometry error the network learns. Offline
the whole drive is known, so a Kalman filter run forwards over it and the RTS smoother run
back (Rauch, Tung and Striebel, AIAA J. 3(8), 1965; Gelb, *Applied Optimal Estimation*,
sect. 5.4) give each second's position from GNSS before *and after* it, tied together by
the odometry.

State at each second boundary: rear-axle east, north (m), the wheel scale ``k`` and the
GNSS error's east and north (m, first-order Gauss-Markov, ``GNSS_SIGMA_M``,
``GNSS_TAU_S``: a receiver's error wanders over tens of seconds, so it is a state, not
white noise). Second ``i`` moves the position by ``k d_i c_i u_i``: ``d_i`` the physics
displacement (nominal radius x the odometry axle's rotation), ``u_i`` the unit vector of
the filter's mid-second heading, ``c_i = sin(theta/2)/(theta/2)`` the chord of the arc
turned by ``theta`` (the heading source's increment). The heading is taken as known, so
the model is linear. Process noise: along-track ``ALONG_VAR_M2_PER_M`` per metre (slip,
radius changes: what the label is to show), cross-track ``CROSS_VAR_M2_PER_M`` per metre,
scale random walk ``SCALE_RW_PER_SQRT_S``. Measurement at each boundary: the antenna
fix less the antenna's offset along the heading = position + GNSS error + white noise
(``WHITE_SIGMA_M``). A gap (a second not following the one before, invalid wheel data, no
heading) is bridged by a large position noise.

The label of second ``i`` is the smoothed displacement ``(p_{i+1} - p_i) . u_i / c_i``,
signed like the GNSS label (reversing negative).
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
from pyproj import Transformer

from whonetd.learn.labels import PROJECT_BELOW_M, LogArrays

GNSS_SIGMA_M: Final = 2.0  # 1-sigma per axis of the receiver's slow error
GNSS_TAU_S: Final = 30.0  # its correlation time (the filter's gnss_corr_time_s)
WHITE_SIGMA_M: Final = 0.1  # fast per-fix noise
ALONG_VAR_M2_PER_M: Final = 2e-5  # m^2 per m travelled: 2 cm a second at 20 m/s
CROSS_VAR_M2_PER_M: Final = 2e-4  # m^2 per m: heading error and lateral slip
STILL_VAR_M2: Final = 1e-6  # m^2 per second at a standstill
SCALE_RW_PER_SQRT_S: Final = 1e-5  # 1/sqrt(s): tyre warm-up, pressure
SCALE_SIGMA0: Final = 0.03
GAP_VAR_M2: Final = 1e4  # a gap: position unknown to 100 m
HEADING_SIGMA0_RAD: Final = 0.05  # the filter's heading error at the start
HEADING_RW_RAD_SQRT_S: Final = 3e-3  # ... and how fast it wanders (gyro bias, turns)
N_STATE: Final = 6


def _local(lat: np.ndarray, lon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """East/north metres of WGS84 points around the first finite one (NaN stays NaN)."""
    ok = np.isfinite(lat) & np.isfinite(lon)
    east = np.full(len(lat), np.nan)
    north = np.full(len(lat), np.nan)
    if not ok.any():
        return east, north
    i0 = int(np.argmax(ok))
    proj = f"+proj=aeqd +lat_0={lat[i0]:.9f} +lon_0={lon[i0]:.9f} +ellps=WGS84 +units=m"
    tr = Transformer.from_crs("EPSG:4326", proj, always_xy=True)
    e, n = tr.transform(lon[ok], lat[ok])
    east[ok], north[ok] = e, n
    return east, north


def smoothed_displacement(
    seconds: LogArrays, radius_m: float, antenna_forward_m: float = 0.0
) -> np.ndarray:
    """Each second's signed rear-axle path length from the RTS-smoothed drive (m); NaN where
    the second cannot carry a label (no heading, invalid wheel data, a gap before it)."""
    heading = np.radians(np.asarray(seconds.heading_deg, dtype=np.float64))
    dpsi = np.nan_to_num(np.asarray(seconds.dpsi_rad, dtype=np.float64))
    rear = np.asarray(seconds.rear_rad, dtype=np.float64)
    valid = np.asarray(seconds.valid, dtype=bool) & np.isfinite(rear) & np.isfinite(heading)
    contiguous = np.asarray(seconds.contiguous, dtype=bool)
    n = len(rear)
    out = np.full(n, np.nan)
    if n == 0:
        return out
    east, north = _local(
        np.asarray(seconds.gnss_lat, dtype=np.float64),
        np.asarray(seconds.gnss_lon, dtype=np.float64),
    )
    # the heading at each boundary, to move the antenna fix to the rear axle
    half = 0.5 * dpsi
    h_b = np.full(n + 1, np.nan)
    h_b[1:] = heading - half  # CW heading: a CCW turn (dpsi > 0) lowers it
    h_b[:-1] = np.where(np.isfinite(h_b[:-1]), h_b[:-1], heading + half)
    ok_b = np.isfinite(east) & np.isfinite(h_b)
    z_e = east - antenna_forward_m * np.sin(h_b)
    z_n = north - antenna_forward_m * np.cos(h_b)
    if not ok_b.any():
        return out
    ux, uy = np.sin(np.nan_to_num(heading)), np.cos(np.nan_to_num(heading))
    small = np.abs(half) < 1e-6
    chord = np.where(small, 1.0, np.sin(half) / np.where(small, 1.0, half))
    d = radius_m * np.nan_to_num(rear)

    phi = math.exp(-1.0 / GNSS_TAU_S)
    q_g = GNSS_SIGMA_M**2 * (1.0 - phi * phi)
    r_white = WHITE_SIGMA_M**2
    H = np.zeros((2, N_STATE))
    H[0, 0] = H[1, 1] = 1.0
    H[0, 4] = H[1, 5] = 1.0
    R = np.eye(2) * r_white

    i0 = int(np.argmax(ok_b))
    x = np.array([z_e[i0], z_n[i0], 1.0, 0.0, 0.0, 0.0])
    g2 = GNSS_SIGMA_M**2
    P = np.diag([r_white, r_white, SCALE_SIGMA0**2, HEADING_SIGMA0_RAD**2, g2, g2])
    # P's position block starts as the GNSS error's: position and error are not told apart
    P[0, 4] = P[4, 0] = P[1, 5] = P[5, 1] = -g2
    P[0, 0] = P[1, 1] = GNSS_SIGMA_M**2 + r_white
    xs_f = np.zeros((n + 1, N_STATE))
    Ps_f = np.zeros((n + 1, N_STATE, N_STATE))
    xs_p = np.zeros((n + 1, N_STATE))
    Ps_p = np.zeros((n + 1, N_STATE, N_STATE))
    Fs = np.zeros((n, N_STATE, N_STATE))
    eye = np.eye(N_STATE)
    stepped = np.zeros(n, dtype=bool)  # second i was propagated by the odometry model
    for k in range(i0, n + 1):
        if k > i0:
            i = k - 1
            F = eye.copy()
            F[4, 4] = F[5, 5] = phi
            Q = np.zeros((N_STATE, N_STATE))
            Q[2, 2] = SCALE_RW_PER_SQRT_S**2
            Q[3, 3] = HEADING_RW_RAD_SQRT_S**2
            Q[4, 4] = Q[5, 5] = q_g
            good = valid[i] and (contiguous[i] or i == 0)
            if good:
                step = d[i] * chord[i]
                F[0, 2], F[1, 2] = step * ux[i], step * uy[i]
                # a heading error delta (clockwise) turns the step by delta: + step delta u_right
                F[0, 3], F[1, 3] = step * uy[i], -step * ux[i]
                along = np.array([ux[i], uy[i]])
                right = np.array([uy[i], -ux[i]])
                dist = abs(step)
                Q[:2, :2] = (ALONG_VAR_M2_PER_M * dist + STILL_VAR_M2) * np.outer(along, along)
                Q[:2, :2] += (CROSS_VAR_M2_PER_M * dist + STILL_VAR_M2) * np.outer(right, right)
                stepped[i] = True
            else:
                Q[0, 0] = Q[1, 1] = GAP_VAR_M2
            x = F @ x
            P = F @ P @ F.T + Q
            Fs[i] = F
        xs_p[k], Ps_p[k] = x, P
        if ok_b[k]:
            y = np.array([z_e[k], z_n[k]]) - H @ x
            S = H @ P @ H.T + R
            K = np.linalg.solve(S, H @ P).T
            x = x + K @ y
            P = (eye - K @ H) @ P
            P = 0.5 * (P + P.T)
        xs_f[k], Ps_f[k] = x, P
    xs = xs_f.copy()
    for k in range(n - 1, i0 - 1, -1):
        C = np.linalg.solve(Ps_p[k + 1], Fs[k] @ Ps_f[k]).T
        xs[k] = xs_f[k] + C @ (xs[k + 1] - xs_p[k + 1])
    dp = np.diff(xs[:, :2], axis=0)
    # along the corrected heading of each second
    delta = 0.5 * (xs[:-1, 3] + xs[1:, 3])
    ux, uy = np.sin(np.nan_to_num(heading) + delta), np.cos(np.nan_to_num(heading) + delta)
    projected = dp[:, 0] * ux + dp[:, 1] * uy
    # the length of the smoothed chord (a heading error would shorten a projection by its
    # cosine), with the projection's sign; the projection itself where the car barely moves
    length = np.hypot(dp[:, 0], dp[:, 1]) * np.where(projected < 0.0, -1.0, 1.0)
    label = np.where(np.abs(projected) < PROJECT_BELOW_M, projected, length) / chord
    usable = stepped.copy()
    usable[:i0] = False
    out[usable] = label[usable]
    return out
