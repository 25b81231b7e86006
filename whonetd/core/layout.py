"""The contract's layout numbers, defined once: the model's input window and the TPV codes.

The model sees one second as 4 wheels x 10 bins of 0.1 s, wheel-major (feature ``w*10 + k``,
wheels in :data:`WHEEL_ORDER`, ``k = 0`` the oldest bin; contract section 6). A published
fix carries gpsd's ``mode`` and ``status`` codes and our ``corrector`` (contract section 4).
"""

from __future__ import annotations

from typing import Final

#: Wheels in the order of the model's features and of the sidecar's ``wheel_order``.
WHEEL_ORDER: Final = ("fl", "fr", "rl", "rr")
#: Bins per second of wheel speeds: the sidecar's ``sample_rate_hz``.
BINS_PER_SECOND: Final = 10
#: Length of one bin (s).
BIN_S: Final = 1.0 / BINS_PER_SECOND
#: Seconds per model step: the sidecar's ``window_s``.
WINDOW_S: Final = 1
#: The paper's features of one step: every wheel's bins of one second.
FEATURES: Final = len(WHEEL_ORDER) * BINS_PER_SECOND

#: TPV ``mode``: no position yet / a horizontal position.
MODE_NO_FIX: Final = 1
MODE_2D: Final = 2
#: TPV ``status``: dead reckoning / a GNSS fix fused in the second up to ``t`` / GNSS alone
#: (gpsd's plain fix: no wheel data, the position follows the fixes).
STATUS_DR: Final = 5
STATUS_GNSS: Final = 6
STATUS_GNSS_ONLY: Final = 1

#: TPV ``corrector``: the neural correction applied to the last closed second / odometry
#: without it / GNSS alone (no wheel data).
CORRECTOR_WHONET: Final = "whonet"
CORRECTOR_PHYSICS: Final = "physics"
CORRECTOR_GNSS: Final = "gnss"


def wheel_features(wheel: str) -> slice:
    """The slice of one step's features that holds ``wheel``'s bins (oldest first)."""
    w = WHEEL_ORDER.index(wheel)
    return slice(w * BINS_PER_SECOND, (w + 1) * BINS_PER_SECOND)
