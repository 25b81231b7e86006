"""What makes a model, or a saved calibration, belong to one car.

A model is trained on one car's wheels: its sidecar's ``car`` records the mapping of wheel
and yaw-rate signals, their units, the ``[vehicle]`` geometry and the wheel scale the filter
calibrated on the training drives (:func:`identity`). The daemon compares it with its config
at start (:func:`mismatches`) and warns once. A state file's calibration belongs to the car,
mapping and model it was made with: :func:`fingerprint` names them, so a restore can drop the
calibration (and keep the position) when one of them changed (:func:`changed`).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from typing import Any, Final

from whonetd.config import DIR_ROLES, WHEEL_ROLES, YAW_DIR_ROLE, YAW_QUALITY_ROLE, Config

#: Roles whose mapping makes the wheel and yaw-rate signals what they are.
MOTION_ROLES: Final = (*WHEEL_ROLES, *DIR_ROLES, "yaw_rate", YAW_DIR_ROLE, YAW_QUALITY_ROLE)
#: Geometry values this far apart (relative) are another car; closer is a re-measurement.
GEOMETRY_TOLERANCE: Final = 0.05
#: ... and this far apart in absolute terms (m), for values near zero (antenna offset).
GEOMETRY_ABS_TOLERANCE_M: Final = 0.02


def mapping(config: Config) -> dict[str, Any]:
    """The wheel and yaw-rate mapping: ``role -> "MESSAGE.SIGNAL"`` and the unit overrides."""
    signals = {
        role: f"{config.signals[role][0]}.{config.signals[role][1]}"
        for role in MOTION_ROLES
        if role in config.signals
    }
    units = {
        key: value
        for key, value in asdict(config.units).items()
        if value is not None and not key.startswith("gnss_")  # GNSS's are not the motion's
    }
    return {"signals": signals, "units": units}


def identity(config: Config, wheel_scales: Sequence[float] = ()) -> dict[str, Any]:
    """The sidecar's ``car``: mapping, ``[vehicle]`` and the filter's calibrated wheel scale.

    ``wheel_scales`` are the filter's wheel scale at the end of each training drive, relative
    to ``[vehicle] wheel_radius_m``; their median and range are recorded.
    """
    car: dict[str, Any] = {**mapping(config), "vehicle": asdict(config.vehicle)}
    finite = sorted(s for s in wheel_scales if math.isfinite(s))
    if finite:
        mid = len(finite) // 2
        median = finite[mid] if len(finite) % 2 else 0.5 * (finite[mid - 1] + finite[mid])
        car["wheel_scale"] = round(median, 5)
        car["wheel_scale_range"] = [round(finite[0], 5), round(finite[-1], 5)]
    return car


def mismatches(car: Mapping[str, Any], config: Config) -> list[str]:
    """How ``config`` differs from a sidecar's ``car`` (empty when it is the same car)."""
    out: list[str] = []
    now = identity(config)
    for key in ("signals", "units"):
        was, got = car.get(key, {}), now[key]
        if not isinstance(was, dict):
            continue
        for name in sorted(set(was) | set(got)):
            if was.get(name) != got.get(name):
                out.append(f"{name} {_shown(got.get(name))} (trained with {_shown(was.get(name))})")
    vehicle = car.get("vehicle", {})
    if isinstance(vehicle, dict):
        for name, value in now["vehicle"].items():
            trained = vehicle.get(name)
            if isinstance(trained, int | float) and _far(float(trained), float(value)):
                out.append(f"{name} {value:g} (trained with {trained:g})")
    return out


def _shown(value: Any) -> str:
    return "unset" if value is None else json.dumps(value)


def _far(a: float, b: float) -> bool:
    gap = abs(a - b)
    return gap > GEOMETRY_ABS_TOLERANCE_M and gap > GEOMETRY_TOLERANCE * max(abs(a), abs(b))


def fingerprint(config: Config, model_bytes: bytes | None) -> dict[str, str]:
    """Digests of ``[vehicle]``, the wheel/yaw mapping and the model file (None: no model)."""
    return {
        "vehicle": _digest(json.dumps(asdict(config.vehicle), sort_keys=True).encode()),
        "mapping": _digest(json.dumps(mapping(config), sort_keys=True).encode()),
        "model": "none" if model_bytes is None else _digest(model_bytes),
    }


def changed(saved: Any, current: Mapping[str, str]) -> list[str]:
    """Which parts of ``current`` differ from a saved fingerprint (none for an old state
    file without one: nothing says it changed)."""
    if not isinstance(saved, dict):
        return []
    return [key for key, value in current.items() if saved.get(key) != value]


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]
