"""Two filters that differ only in how smooth they take the GNSS receiver's error to be,
weighed by how well each predicts the fixes (multiple-model adaptive estimation).

Receivers differ more than one model covers. A consumer receiver smooths its output: its
1-3 m absolute error wanders over minutes, yet position differences are off by a few
decimetres over 20 s (measured on a real car: 0.22 m over 1 s, 0.40 m over 20 s). An urban
one, with multipath, wanders from second to second. A filter that takes every receiver's
error to be first-order Gauss-Markov is safe on both, but on the smooth one it trusts the
track of the fixes less than it could: after 20 s of GNSS its heading and yaw-rate bias
sigmas are several times their errors, and so is ``eph`` after an outage. One that takes it
to be second order (smooth) is over-confident on the rough one and gates out its fixes.

The bank runs both on the same inputs. A twin of each, fed one fix a second (every fix of a
1 Hz receiver; position, course and speed, with the odometry in between as one step), scores
it by the log-likelihood of that fix under its prediction, counted only when every twin
fused it: an outlier (a multipath jump), or a twin still rejecting fixes that another has
already re-initialised on, says nothing of how smooth the receiver is (and a likelihood
capped at the gate would favour the filter that claims the smaller covariance). One second
is where the two models differ most (a first-order error moves by ``sigma sqrt(2 / tau)`` in
a second, a second-order one hardly at all), while at 10 Hz both overstate a fix's white
noise alike and the likelihood would tell nothing. Scores fade over ``forget_s`` (receivers
change with the sky), and the filter ahead by more than ``switch_log_odds`` leads: its state
is the one published. The first-order filter, the safe one, leads until the fixes show
otherwise; it also takes the receiver to be further off than its HDOP claims
(``ROUGH_SIGMA_FACTOR``). The second-order filter, once two fixes give it the heading, goes
back over the fixes before it (``heading_rewind``); the twins do not, so that going back
scores neither model better.

Pure like the filter: no I/O, no clock. The bank has the filter's interface, so the
pipeline does not know which it drives.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, Final

import numpy as np

from whonetd.core.fusion import MAX_PREDICT_DT_S, Filter, FilterConfig, UpdateResult

#: The receiver error's Gauss-Markov order in each of the bank's filters: rough (urban,
#: multipath) first, the one that leads until the fixes say otherwise; smooth second.
RECEIVER_ORDERS: Final = (1, 2)
#: The rough model's slow error: the claimed sigma times this, over the time constant times
#: its square. What makes fixes rough (multipath, reflections) is not in HDOP, which is the
#: satellites' geometry alone, so a receiver taken for rough is taken to be further off than
#: it claims, while its wander from fix to fix (``2 sigma^2 / tau``) stays as it was.
ROUGH_SIGMA_FACTOR: Final = 1.5
FORGET_S: Final = 120.0  # s, the scores' memory: a receiver's conditions change with the sky
SWITCH_LOG_ODDS: Final = math.log(100.0)  # another filter leads once 100 times likelier
SCORE_INTERVAL_S: Final = 1.0  # s between the fixes the scoring twins are fed


def _score_slack(now_s: float, prev_fix_s: float | None) -> float:
    """How much sooner than ``SCORE_INTERVAL_S`` after the last scored fix the one at
    ``now_s`` may be scored, given the fix before it at ``prev_fix_s``: half the fix period
    for a receiver that reports about once a second, where a fix that lands a step of the
    odometry early would otherwise wait a whole second (at 1 Hz a third of the fixes went
    unscored); none for faster ones, whose next fix is at most one short period later."""
    if prev_fix_s is None:
        return 0.0
    period = min(max(now_s - prev_fix_s, 0.0), SCORE_INTERVAL_S)
    return 0.5 * period if period > 0.5 * SCORE_INTERVAL_S else 0.0


def _receiver_model(config: FilterConfig, order: int) -> FilterConfig:
    """``config`` for the bank's filter of receiver-error ``order``: the smooth one goes back
    over the fixes before the heading once it has it, the rough one does not."""
    if order != 1:
        return dataclasses.replace(config, gnss_order=order, heading_rewind=True)
    return dataclasses.replace(
        config,
        gnss_order=order,
        gnss_sigma_factor=config.gnss_sigma_factor * ROUGH_SIGMA_FACTOR,
        gnss_tau_s=config.gnss_tau_s * ROUGH_SIGMA_FACTOR**2,
    )


class FilterBank:
    """Filters alike but for ``gnss_order``, stepped together; the likeliest one leads."""

    def __init__(
        self,
        config: FilterConfig,
        orders: Sequence[int] = RECEIVER_ORDERS,
        *,
        forget_s: float = FORGET_S,
        switch_log_odds: float = SWITCH_LOG_ODDS,
    ) -> None:
        """One filter per receiver order, the first leading, and a scoring twin of each."""
        if not orders:
            raise ValueError("a filter bank needs at least one receiver order")
        self.base_config = config  # before each order's receiver model
        configs = [_receiver_model(config, order) for order in orders]
        self.members = [Filter(c) for c in configs]
        # A twin that split a step or a jump in the fixes would hide the fixes its model
        # predicted worst from its score: the twins fuse or reject them as they come.
        self.scorers = [
            Filter(
                dataclasses.replace(c, step_rejections=0, jump_chi2=math.inf, heading_rewind=False)
            )
            for c in configs
        ]
        self.forget_s = forget_s
        self.switch_log_odds = switch_log_odds
        self.scores = np.zeros(len(self.members))  # faded sums of fix log-likelihoods
        self.lead = 0
        self.switches = 0  # count of changes of the leading filter
        self._last_scored_t_s: float | None = None
        self._last_fix_t_s: float | None = None  # the filters' time at the last fix
        self.scored_fixes = 0  # count of fixes the twins were fed
        self._scoring = False  # the twins take the course and speed of the fix they scored
        self._pending: list[float] = [0.0, 0.0, 0.0]  # the twins' odometry: ds, dpsi, dt
        self._pending_gyro = True

    @property
    def leader(self) -> Filter:
        """The filter whose state is published."""
        return self.members[self.lead]

    @property
    def config(self) -> FilterConfig:
        """The leading filter's tuning."""
        return self.leader.config

    # --- what every filter does ------------------------------------------------------------

    def predict(self, ds_m: float, dpsi_rad: float, dt_s: float, *, gyro: bool) -> None:
        """:meth:`Filter.predict` on the published filters; the twins sum the step into the
        one they take before their next fix. The scores fade with ``dt_s``."""
        ignored, before = self.members[0].ignored_inputs, self.members[0].t_s
        for f in self.members:
            f.predict(ds_m, dpsi_rad, dt_s, gyro=gyro)
        self._scoring = False
        if self.members[0].ignored_inputs != ignored:
            return
        if gyro != self._pending_gyro:
            self._flush_twins()
        pending = self._pending
        pending[0] += ds_m
        pending[1] += dpsi_rad
        pending[2] += dt_s
        self._pending_gyro = gyro
        if pending[2] >= MAX_PREDICT_DT_S / 2.0:
            self._flush_twins()
        self._fade(self.members[0].t_s - before)

    def coast(self, dt_s: float) -> None:
        """:meth:`Filter.coast` on every filter; the scores fade with ``dt_s``."""
        self._flush_twins()
        before = self.members[0].t_s
        for f in self._all():
            f.coast(dt_s)
        self._fade(self.members[0].t_s - before)

    def displace(self, ds_m: float) -> None:
        """:meth:`Filter.displace` on every filter."""
        self._flush_twins()
        for f in self._all():
            f.displace(ds_m)

    def update_position(
        self, east_m: float, north_m: float, sigma_m: float | None = None, lag_s: float = 0.0
    ) -> UpdateResult:
        """:meth:`Filter.update_position` on every filter; once a second the twins score
        theirs by the fix's likelihood. The leader's result is returned."""
        results = [f.update_position(east_m, north_m, sigma_m, lag_s) for f in self.members]
        last, now = self._last_scored_t_s, self.members[0].t_s
        prev, self._last_fix_t_s = self._last_fix_t_s, now
        if last is None or now - last >= SCORE_INTERVAL_S - _score_slack(now, prev) - 1e-6:
            self.scored_fixes += 1
            self._last_scored_t_s = now
            self._scoring = True
            self._flush_twins()
            scored = [f.update_position(east_m, north_m, sigma_m, lag_s) for f in self.scorers]
            if all(r is UpdateResult.ACCEPTED for r in scored):
                self.scores += [f.fix_log_likelihood or 0.0 for f in self.scorers]
                self._elect()
        return results[self.lead]

    def update_course(
        self, course_deg: float, speed_mps: float, *, reversing: bool | None = None
    ) -> UpdateResult:
        """:meth:`Filter.update_course` on the published filters, and on the twins with the
        fix they scored; the leader's result."""
        results = [f.update_course(course_deg, speed_mps, reversing=reversing) for f in self._fed()]
        return results[self.lead]

    def update_speed(self, speed_mps: float) -> UpdateResult:
        """:meth:`Filter.update_speed` as :meth:`update_course`; the leader's result."""
        results = [f.update_speed(speed_mps) for f in self._fed()]
        return results[self.lead]

    def reset_calibration(self, *, yaw_scale: bool = False) -> None:
        """:meth:`Filter.reset_calibration` on every filter."""
        self._flush_twins()
        for f in self._all():
            f.reset_calibration(yaw_scale=yaw_scale)

    def restore(self, snap: dict[str, Any], off_s: float) -> None:
        """Every filter from the one snapshot (the leader's, as saved), the scores afresh: the
        fixes after the restart choose again within seconds. A bad snapshot raises
        :class:`~whonetd.errors.SnapshotError` with every filter left as it was (they are
        alike but for the receiver order, so the first to read it raises)."""
        for f in self._all():
            f.restore(snap, off_s)
        self._pending = [0.0, 0.0, 0.0]
        self._scoring = False
        self._last_scored_t_s = None
        self._last_fix_t_s = None
        self.scores[:] = 0.0
        self.lead = 0

    def snapshot(self) -> dict[str, Any]:
        """The leading filter's snapshot: the state file holds one filter's format."""
        return self.leader.snapshot()

    # --- what is published: the leader's ----------------------------------------------------

    @property
    def initialised(self) -> bool:
        """:attr:`Filter.initialised` of the leader."""
        return self.leader.initialised

    @property
    def heading_known(self) -> bool:
        """:attr:`Filter.heading_known` of the leader."""
        return self.leader.heading_known

    @property
    def x(self) -> np.ndarray:
        """:attr:`Filter.x` of the leader."""
        return self.leader.x

    @property
    def P(self) -> np.ndarray:
        """:attr:`Filter.P` of the leader."""
        return self.leader.P

    @property
    def east_m(self) -> float:
        """:attr:`Filter.east_m` of the leader."""
        return self.leader.east_m

    @property
    def north_m(self) -> float:
        """:attr:`Filter.north_m` of the leader."""
        return self.leader.north_m

    @property
    def track_deg(self) -> float:
        """:attr:`Filter.track_deg` of the leader."""
        return self.leader.track_deg

    @property
    def wheel_scale(self) -> float:
        """:attr:`Filter.wheel_scale` of the leader."""
        return self.leader.wheel_scale

    @property
    def yaw_bias_rad_s(self) -> float:
        """:attr:`Filter.yaw_bias_rad_s` of the leader."""
        return self.leader.yaw_bias_rad_s

    @property
    def yaw_scale_error(self) -> float:
        """:attr:`Filter.yaw_scale_error` of the leader."""
        return self.leader.yaw_scale_error

    @property
    def speed_mps(self) -> float:
        """:attr:`Filter.speed_mps` of the leader."""
        return self.leader.speed_mps

    @property
    def coasting(self) -> bool:
        """:attr:`Filter.coasting` of the leader."""
        return self.leader.coasting

    @property
    def receiver_error_m(self) -> tuple[float, float]:
        """:attr:`Filter.receiver_error_m` of the leader."""
        return self.leader.receiver_error_m

    @property
    def receiver_order(self) -> int:
        """The receiver-error order of the leading filter (1 rough, 2 smooth)."""
        return self.leader.config.gnss_order

    @property
    def ignored_inputs(self) -> int:
        """Invalid inputs (every filter sees the same ones)."""
        return self.members[0].ignored_inputs

    @property
    def steps_absorbed(self) -> int:
        """Steps in the fixes split (:meth:`Filter._absorb_step`) by the first filter, which
        leads at the start and always runs: a count that only grows."""
        return self.members[0].steps_absorbed

    @property
    def jumps_absorbed(self) -> int:
        """Fixes inside the gate split as jumps by the first filter (as :attr:`steps_absorbed`)."""
        return self.members[0].jumps_absorbed

    @property
    def finite_resets(self) -> int:
        """Non-finite states replaced by the last good one, over the published filters."""
        return sum(f.finite_resets for f in self.members)

    def eph_m(self) -> float:
        """:meth:`Filter.eph_m` of the leader."""
        return self.leader.eph_m()

    def calibration(self) -> dict[str, float]:
        """:meth:`Filter.calibration` of the leader, with its receiver order."""
        return {**self.leader.calibration(), "receiver_order": self.receiver_order}

    # --- weighing ---------------------------------------------------------------------------

    def _all(self) -> list[Filter]:
        """The published candidates and their scoring twins."""
        return self.members + self.scorers

    def _fed(self) -> list[Filter]:
        """The filters a fix's course and speed go to: the twins only with a scored fix."""
        return self._all() if self._scoring else self.members

    def _flush_twins(self) -> None:
        """Hand the twins the odometry summed since their last step, as one step."""
        ds, dpsi, dt = self._pending
        if dt > 0.0:
            for f in self.scorers:
                f.predict(ds, dpsi, dt, gyro=self._pending_gyro)
        self._pending = [0.0, 0.0, 0.0]

    def _fade(self, dt_s: float) -> None:
        """Scores forget with time constant ``forget_s`` over the ``dt_s`` the filters took;
        only their differences matter."""
        if dt_s > 0.0:
            self.scores *= math.exp(-dt_s / self.forget_s)

    def _elect(self) -> None:
        """The best-scoring filter leads once it is ``switch_log_odds`` ahead of the leader."""
        best = int(np.argmax(self.scores))
        if best != self.lead and self.scores[best] - self.scores[self.lead] > self.switch_log_odds:
            self.lead = best
            self.switches += 1
