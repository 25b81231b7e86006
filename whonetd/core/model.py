"""The WhONet step at run time: the sidecar checks, the onnxruntime corrector and a numpy twin.

A corrector turns the last ``seq_len`` seconds of raw wheel speeds (rad/s, 4 wheels x 10
bins, wheel-major: feature ``w*10 + k``, wheels fl, fr, rl, rr, ``k = 0`` the oldest 0.1 s
bin; the last step is the second being corrected) into the metres to add to the physics
displacement of that second (contract section 6). "No model" is :class:`PhysicsOnly`, whose
correction is 0, so the pipeline has no branch for it.

A window in which every wheel speed is exactly zero (parked, or crawling below the wheel
sensors' drop-out speed for all of it) gets no correction, whatever the network says. On
such windows the GNSS labels are noise about a median of +6 mm with a +-5 cm spread, so
the training loss is flat there and the network's output drifts (+25 mm on the shipped
model); 0 is as good on the training labels (MAE 0.0687 m vs 0.0705 for the network's
output) and exact when parked, so a car waiting at a light through an outage does not creep.

Nothing here touches files: :func:`whonetd.shell.loaders.load_model` reads the pair and
hands :func:`corrector_from_bytes` the bytes and the sidecar's text. Run time needs numpy
and onnxruntime only, never torch or the onnx package.
"""

from __future__ import annotations

import json
import logging
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Protocol

import numpy as np

from whonetd.core import features as extra_features
from whonetd.core.layout import (
    BINS_PER_SECOND,
    CORRECTOR_PHYSICS,
    CORRECTOR_WHONET,
    FEATURES,
    WHEEL_ORDER,
    WINDOW_S,
)
from whonetd.errors import ModelError

LOG = logging.getLogger(__name__)

ARCHITECTURES: Final = ("rnn", "gru", "lstm", "idnn")
#: What the output is relative to (contract section 6): ``physics``, corrected = wheel scale x
#: (physics + output); ``calibrated``, corrected = wheel scale x physics + output.
TARGETS: Final = ("physics", "calibrated")
#: Named inputs after the 40 wheel samples that the pipeline can compute (contract section 6).
EXTRA_FEATURES: Final[tuple[str, ...]] = extra_features.NAMES
RADIUS_WARN_FRACTION: Final = 0.05  # sidecar radius this far from the config's: another car
INPUT_NAME: Final = "wheels"
OUTPUT_NAME: Final = "correction"
_MIN_SPAN: Final = 1e-6  # rad/s; a feature whose max-min is below this is divided by 1 instead

_REQUIRED_KEYS: Final = (
    "format",
    "seq_len",
    "sample_rate_hz",
    "window_s",
    "wheel_order",
    "radius_m",
    "min",
    "max",
)


def sidecar_path(model_path: Path) -> Path:
    """The sidecar of ``MODEL.onnx``: ``MODEL.json`` beside it."""
    return model_path.with_suffix(".json")


def _is_int(value: Any) -> bool:
    """True for a JSON integer (bool is not one)."""
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    """True for a finite JSON number (bool is not one)."""
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _describe(value: Any) -> str:
    """A short rendering of a sidecar value for an error message."""
    text = json.dumps(value) if not isinstance(value, float) or math.isfinite(value) else "NaN"
    return text if len(text) <= 60 else text[:57] + "..."


def _feature_vector(source: str, key: str, value: Any, width: int) -> np.ndarray:
    """Validate ``min`` or ``max``: a list of ``width`` finite numbers, as float32."""
    if not isinstance(value, list):
        raise ModelError(
            f"{source}: {key} must be a list of {width} numbers, got {_describe(value)}"
        )
    if len(value) != width:
        raise ModelError(
            f"{source}: {key} must be a list of {width} numbers, got a list of {len(value)}"
        )
    bad = [i for i, v in enumerate(value) if not _is_number(v)]
    if bad:
        raise ModelError(
            f"{source}: {key} must be a list of {width} numbers, "
            f"got {_describe(value[bad[0]])} at index {bad[0]}"
        )
    return np.asarray(value, dtype=np.float32)


@dataclass(frozen=True, eq=False)
class Sidecar:
    """The contents of ``MODEL.json`` (contract section 6), validated for what the pipeline serves.

    ``feature_min`` and ``feature_max`` are the sidecar's ``min`` and ``max`` (40 in rad/s,
    then one per name in ``features``); ``radius_m`` is the rolling radius the labels used;
    ``min_speed_mps`` (0: none) the wheel speed below which the model makes no correction.
    """

    seq_len: int
    radius_m: float
    feature_min: np.ndarray
    feature_max: np.ndarray
    architecture: str = "rnn"
    hidden_units: int | None = None
    format: int = 1
    sample_rate_hz: int = BINS_PER_SECOND
    window_s: int = WINDOW_S
    wheel_order: tuple[str, ...] = WHEEL_ORDER
    parameters: int | None = None
    trained_on: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    created: str | None = None
    target: str = "physics"
    features: tuple[str, ...] = ()
    min_speed_mps: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def width(self) -> int:
        """Inputs per step: the 40 wheel samples and the named features."""
        return FEATURES + len(self.features)

    def inputs(self, x: np.ndarray) -> np.ndarray:
        """Raw ``[..., 40]`` wheel samples -> ``[..., width]`` raw inputs, features appended."""
        return extra_features.extend(x, self.features) if self.features else x

    @classmethod
    def from_dict(cls, data: Any, source: str) -> Sidecar:
        """Validate a parsed sidecar; raise ModelError naming ``source`` and the fault."""
        if not isinstance(data, dict):
            raise ModelError(f"{source}: expected a JSON object, got {type(data).__name__}")
        for key in _REQUIRED_KEYS:
            if key not in data:
                raise ModelError(f"{source}: missing key {key!r}")
        if not _is_int(data["format"]) or data["format"] != 1:
            raise ModelError(f"{source}: format must be 1, got {_describe(data['format'])}")
        seq_len = data["seq_len"]
        if not _is_int(seq_len) or seq_len < 1:
            raise ModelError(f"{source}: seq_len must be an integer >= 1, got {_describe(seq_len)}")
        rate = data["sample_rate_hz"]
        if not _is_number(rate) or rate != BINS_PER_SECOND:
            raise ModelError(
                f"{source}: sample_rate_hz must be {BINS_PER_SECOND}, got {_describe(rate)}"
            )
        window = data["window_s"]
        if not _is_number(window) or window != WINDOW_S:
            raise ModelError(f"{source}: window_s must be {WINDOW_S}, got {_describe(window)}")
        order = data["wheel_order"]
        if order != list(WHEEL_ORDER):
            raise ModelError(
                f"{source}: wheel_order must be {json.dumps(list(WHEEL_ORDER))}, "
                f"got {_describe(order)}"
            )
        radius = data["radius_m"]
        if not _is_number(radius) or radius <= 0:
            raise ModelError(
                f"{source}: radius_m must be a positive number, got {_describe(radius)}"
            )
        architecture = data.get("architecture", "rnn")
        if architecture not in ARCHITECTURES:
            raise ModelError(
                f"{source}: architecture must be one of {', '.join(ARCHITECTURES)}, "
                f"got {_describe(architecture)}"
            )
        hidden = data.get("hidden_units")
        if hidden is not None and (not _is_int(hidden) or hidden < 1):
            raise ModelError(
                f"{source}: hidden_units must be an integer >= 1, got {_describe(hidden)}"
            )
        parameters = data.get("parameters")
        if parameters is not None and not _is_int(parameters):
            raise ModelError(
                f"{source}: parameters must be an integer, got {_describe(parameters)}"
            )
        features = data.get("features", [])
        if not isinstance(features, list) or not all(isinstance(f, str) for f in features):
            raise ModelError(
                f"{source}: features must be a list of names, got {_describe(features)}"
            )
        unknown = extra_features.unknown(features)
        if unknown:
            raise ModelError(
                f"{source}: feature {unknown[0]!r} is not one this pipeline computes "
                f"(known: {', '.join(EXTRA_FEATURES)})"
            )
        if len(set(features)) != len(features):
            raise ModelError(f"{source}: features name one twice: {_describe(features)}")
        width = FEATURES + len(features)
        target = data.get("target", "physics")
        if target not in TARGETS:
            raise ModelError(
                f"{source}: target must be one of {', '.join(TARGETS)}, got {_describe(target)}"
            )
        min_speed = data.get("min_speed_mps", 0.0)
        if not _is_number(min_speed) or min_speed < 0:
            raise ModelError(
                f"{source}: min_speed_mps must be a number >= 0, got {_describe(min_speed)}"
            )
        known = {
            *_REQUIRED_KEYS,
            "min_speed_mps",
            "target",
            "features",
            "architecture",
            "hidden_units",
            "parameters",
            "trained_on",
            "metrics",
            "created",
        }
        return cls(
            seq_len=seq_len,
            radius_m=float(radius),
            feature_min=_feature_vector(source, "min", data["min"], width),
            feature_max=_feature_vector(source, "max", data["max"], width),
            architecture=architecture,
            hidden_units=hidden,
            parameters=parameters,
            trained_on=dict(data.get("trained_on") or {}),
            metrics=dict(data.get("metrics") or {}),
            created=data.get("created"),
            target=target,
            features=tuple(features),
            min_speed_mps=float(min_speed),
            extra={k: v for k, v in data.items() if k not in known},
        )

    def to_dict(self) -> dict[str, Any]:
        """The sidecar as JSON-ready data, keys in the contract's order."""
        data: dict[str, Any] = {
            "format": self.format,
            "architecture": self.architecture,
            "hidden_units": self.hidden_units,
            "seq_len": self.seq_len,
            "sample_rate_hz": self.sample_rate_hz,
            "window_s": self.window_s,
            "wheel_order": list(self.wheel_order),
            "radius_m": self.radius_m,
            "min": [float(v) for v in self.feature_min],
            "max": [float(v) for v in self.feature_max],
            "parameters": self.parameters,
            "trained_on": self.trained_on,
            "metrics": self.metrics,
            "created": self.created,
            "target": self.target,
            "features": list(self.features),
            "min_speed_mps": self.min_speed_mps,
        }
        data.update(self.extra)
        return data


class Normaliser:
    """``(x - min) / (max - min)`` per feature, not clipped; a constant feature divides by 1."""

    def __init__(self, feature_min: np.ndarray, feature_max: np.ndarray) -> None:
        """Keep float32 offset and reciprocal span, broadcast over the last axis."""
        lo = np.asarray(feature_min, dtype=np.float32)
        span = np.asarray(feature_max, dtype=np.float32) - lo
        span = np.where(np.abs(span) < _MIN_SPAN, np.float32(1.0), span)
        self.offset = lo
        self.scale = (np.float32(1.0) / span).astype(np.float32)

    def __call__(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Normalise raw ``x [..., F]`` into ``out`` (allocated when None)."""
        out = np.subtract(x, self.offset, out=out, dtype=np.float32)
        np.multiply(out, self.scale, out=out)
        return out


class StepInputs:
    """One ``[seq_len, 40]`` window's normalised model inputs, written into a buffer.

    The daemon does this once a second, and at that size numpy's per-call cost is the time:
    the 40 samples' normalisation and every product feature's two factors, normalisation
    folded in, come out of one matrix product of the augmented step
    (:func:`whonetd.core.features.factor_maps`; the wheels' |second differences| in it make
    the wheel-jerk terms products too), in seven numpy calls where separate passes took a
    dozen more (without named features, the two of :class:`Normaliser`). The sensor
    drop-out terms after them are constants on a window with no zero sample, computed only
    on the others. Names in another order take the general path. float32, as the model's
    input; equal to :class:`Normaliser` of :meth:`Sidecar.inputs` to float32 rounding
    (``tests/test_model.py``).
    """

    def __init__(self, sidecar: Sidecar) -> None:
        """Fold the sidecar's normalisation into the step's matrices; buffers for one window."""
        norm = self._normalise = Normaliser(sidecar.feature_min, sidecar.feature_max)
        self._sidecar = sidecar
        lo, scale = norm.offset.astype(np.float64), norm.scale.astype(np.float64)
        names = sidecar.features
        count = sum(1 for n in names if n not in extra_features.DROPOUT)
        self._fast = all(n not in extra_features.DROPOUT for n in names[:count])
        self._dropout = tuple(names[count:])
        left, right = extra_features.factor_maps(names[:count] if self._fast else ())
        matrix = np.zeros((extra_features.AUGMENTED, FEATURES + 2 * count))
        matrix[:FEATURES, :FEATURES] = np.diag(scale[:FEATURES])
        matrix[FEATURES, :FEATURES] = -lo[:FEATURES] * scale[:FEATURES]
        if self._fast:
            matrix[:, FEATURES : FEATURES + count] = left
            matrix[:, FEATURES + count :] = right * scale[FEATURES : FEATURES + count]
        self._matrix = matrix.astype(np.float32)
        self._offset = (lo[FEATURES:] * scale[FEATURES:]).astype(np.float32)
        self._dropout_zero = -self._offset[count:]  # the drop-out terms' value at 0, normalised
        self._abs_map = extra_features.abs_map().astype(np.float32)
        rows = sidecar.seq_len
        self._step = np.zeros((rows, extra_features.AUGMENTED), np.float32)
        self._step[:, FEATURES] = 1.0
        self._abs = np.empty((rows, extra_features.AUGMENTED - FEATURES - 1), np.float32)
        self._terms = np.empty((rows, FEATURES + 2 * count), np.float32)
        self._count = count

    def __call__(self, steps: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Raw ``steps`` ``[seq_len, 40]`` -> normalised inputs in ``out`` ``[seq_len, width]``."""
        if not self._fast:
            return self._normalise(self._sidecar.inputs(steps), out)
        step, terms, k, norm = self._step, self._terms, self._count, self._normalise
        if k == 0 and not self._dropout:  # the 40 samples alone: two calls
            return self._normalise(steps, out)
        np.copyto(step[:, :FEATURES], steps)
        np.dot(steps, self._abs_map, out=self._abs)  # np.dot: a third faster than matmul here
        np.abs(self._abs, out=step[:, FEATURES + 1 :])
        np.dot(step, self._matrix, out=terms)
        out[:, :FEATURES] = terms[:, :FEATURES]
        named = out[:, FEATURES : FEATURES + k]
        np.multiply(terms[:, FEATURES : FEATURES + k], terms[:, FEATURES + k :], out=named)
        np.subtract(named, self._offset[:k], out=named)
        if self._dropout:
            tail = out[:, FEATURES + k :]
            if np.count_nonzero(steps) == steps.size:  # no zero sample: every term is 0
                tail[...] = self._dropout_zero
            else:
                raw = extra_features.dropout_terms(steps, self._dropout)
                tail_lo, tail_scale = norm.offset[FEATURES + k :], norm.scale[FEATURES + k :]
                np.subtract(raw, tail_lo, out=tail, casting="same_kind")
                np.multiply(tail, tail_scale, out=tail)
        return out


class Corrector(Protocol):
    """One WhONet step: the metres to add to the physics displacement of the last second."""

    name: str  # "whonet" or "physics": the TPV's ``corrector`` field
    seq_len: int  # seconds of history the step needs, the second being corrected included
    radius_m: float | None  # rolling radius the model's labels used; None without a model
    target: str  # one of TARGETS: what the output adds to

    def correct(self, steps: np.ndarray) -> float:
        """``steps`` float32 ``[seq_len, 40]`` raw rad/s -> metres to add (0 if all zero;
        NaN, not applied, where the model does not serve the window)."""
        ...


class BatchCorrector(Corrector, Protocol):
    """A corrector that also takes many windows at once (the evaluator and trainer score a
    whole log in a few calls; the pipeline only ever corrects one second)."""

    def correct_batch(self, x: np.ndarray) -> np.ndarray:
        """``x`` ``[B, seq_len, 40]`` raw rad/s -> ``[B]`` metres to add."""
        ...


class PhysicsOnly:
    """No neural correction: the physics displacement stands (``--model none``)."""

    name: str = CORRECTOR_PHYSICS
    seq_len: int = 1
    radius_m: float | None = None
    target: str = "physics"

    def correct(self, steps: np.ndarray) -> float:
        """Always 0 m."""
        return 0.0

    def correct_batch(self, x: np.ndarray) -> np.ndarray:
        """Zeros, one per row."""
        return np.zeros(len(x), dtype=np.float32)


def _check_steps(steps: np.ndarray, seq_len: int) -> None:
    """Guard the one-step input shape; a wrong shape is a programming error, not bad data."""
    if steps.shape != (seq_len, FEATURES):
        raise ValueError(f"expected steps of shape ({seq_len}, {FEATURES}), got {steps.shape}")


class OnnxCorrector:
    """WhONet through onnxruntime: CPU provider, one thread, input and output bound once."""

    name: str = CORRECTOR_WHONET

    def __init__(self, onnx_bytes: bytes, sidecar: Sidecar, source: str) -> None:
        """Open the session from bytes (so external data cannot resolve) and check its shape."""
        import onnxruntime as ort

        external = _external_tensor(onnx_bytes)
        if external is not None:
            raise ModelError(
                f"{source}: tensor {external!r} is stored as external data; "
                "the model must be one self-contained file"
            )
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.log_severity_level = 3
        try:
            self._session = ort.InferenceSession(
                onnx_bytes, sess_options=options, providers=["CPUExecutionProvider"]
            )
        except Exception as err:  # onnxruntime raises its own untyped errors
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise ModelError(f"{source}: onnxruntime cannot load the model: {first}") from err
        _check_signature(self._session, sidecar.seq_len, sidecar.width, source)
        self.sidecar = sidecar
        self.seq_len = sidecar.seq_len
        self.radius_m: float | None = sidecar.radius_m
        self.target = sidecar.target
        self._normalise = Normaliser(sidecar.feature_min, sidecar.feature_max)
        self._step_inputs = StepInputs(sidecar)
        self._input = np.zeros((1, self.seq_len, sidecar.width), dtype=np.float32)
        self._output = np.zeros((1, 1), dtype=np.float32)
        self._binding = self._session.io_binding()
        self._binding.bind_ortvalue_input(INPUT_NAME, ort.OrtValue.ortvalue_from_numpy(self._input))
        self._binding.bind_ortvalue_output(
            OUTPUT_NAME, ort.OrtValue.ortvalue_from_numpy(self._output)
        )

    def correct(self, steps: np.ndarray) -> float:
        """Normalise into the bound input buffer, run once, return metres to add."""
        _check_steps(steps, self.seq_len)
        unserved = _unserved(steps, self.sidecar)
        if unserved is not None:
            return unserved
        self._step_inputs(steps, out=self._input[0])
        self._session.run_with_iobinding(self._binding)
        return float(self._output[0, 0])

    def correct_batch(self, x: np.ndarray) -> np.ndarray:
        """Batch form for the evaluator and trainer: ``[B, seq_len, 40]`` -> ``[B]`` metres."""
        if x.ndim != 3 or x.shape[1:] != (self.seq_len, FEATURES):
            raise ValueError(f"expected [B, {self.seq_len}, {FEATURES}], got {x.shape}")
        if len(x) == 0:
            return np.zeros(0, dtype=np.float32)
        inputs = self._normalise(self.sidecar.inputs(x))
        y = self._session.run([OUTPUT_NAME], {INPUT_NAME: inputs})[0]
        return _zero_unserved(x, np.asarray(y, dtype=np.float32).reshape(-1), self.sidecar)


def _unserved(steps: np.ndarray, sidecar: Sidecar) -> float | None:
    """One window's output without the network: 0 standing still (module docstring), NaN
    (not applied) slower than the model serves; None where the network decides."""
    if np.count_nonzero(steps) == 0:  # a third of any()'s time on one window
        return 0.0
    if sidecar.min_speed_mps > 0.0 and too_slow(steps[None], sidecar)[0]:
        return math.nan
    return None


def _zero_unserved(x: np.ndarray, y: np.ndarray, sidecar: Sidecar) -> np.ndarray:
    """Zero the corrections of windows standing still or slower than the model serves (the
    batch form of :func:`_unserved`)."""
    y[~x.reshape(len(x), -1).any(axis=1) | too_slow(x, sidecar)] = 0.0
    return y


def too_slow(x: np.ndarray, sidecar: Sidecar) -> np.ndarray:
    """Per window of ``[B, seq_len, >=40]`` raw inputs: slower than the model serves?"""
    return slow_windows(x, sidecar.radius_m, sidecar.min_speed_mps)


def slow_windows(x: np.ndarray, radius_m: float, min_speed_mps: float) -> np.ndarray:
    """Per window: has any wheel sample of any step a speed below ``min_speed_mps``?

    Near walking pace tone-ring sensors read zero and time their edges coarsely; a model
    trained without those windows (``whonet-train --min-speed``) makes no correction there.
    """
    if min_speed_mps <= 0.0:
        return np.zeros(len(x), dtype=bool)
    slowest = np.abs(x[..., :FEATURES]).reshape(len(x), -1).min(axis=1)
    return slowest * radius_m < min_speed_mps


def _check_signature(session: Any, seq_len: int, width: int, source: str) -> None:
    """The graph must take float32 ``[batch, seq_len, width]`` and give ``[batch, 1]``."""
    inputs = session.get_inputs()
    outputs = session.get_outputs()
    if len(inputs) != 1:
        raise ModelError(f"{source}: expected 1 input, got {len(inputs)}")
    if len(outputs) != 1:
        raise ModelError(f"{source}: expected 1 output, got {len(outputs)}")
    inp, out = inputs[0], outputs[0]
    if inp.type != "tensor(float)":
        raise ModelError(f"{source}: input {inp.name!r} must be float32, got {inp.type}")
    shape = list(inp.shape)
    if len(shape) != 3 or shape[1] != seq_len or shape[2] != width or isinstance(shape[0], int):
        raise ModelError(
            f"{source}: input {inp.name!r} must have shape [batch, {seq_len}, {width}] "
            f"(seq_len and features from the sidecar), got {shape}"
        )
    oshape = list(out.shape)
    if out.type != "tensor(float)" or len(oshape) != 2 or oshape[1] != 1:
        raise ModelError(
            f"{source}: output {out.name!r} must be float32 [batch, 1], got {out.type} {oshape}"
        )
    if inp.name != INPUT_NAME or out.name != OUTPUT_NAME:
        raise ModelError(
            f"{source}: expected input {INPUT_NAME!r} and output {OUTPUT_NAME!r}, "
            f"got {inp.name!r} and {out.name!r}"
        )


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    """Decode a protobuf varint at ``pos``; return (value, next position)."""
    value = shift = 0
    while True:
        if pos >= len(buf):
            raise ValueError("truncated varint")
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return value, pos
        shift += 7


def _fields(buf: bytes) -> list[tuple[int, int, Any]]:
    """Split one protobuf message into (field number, wire type, value) triples."""
    out: list[tuple[int, int, Any]] = []
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        value: int | bytes
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = buf[pos : pos + 8], pos + 8
        elif wire == 2:
            length, pos = _varint(buf, pos)
            value, pos = buf[pos : pos + length], pos + length
        elif wire == 5:
            value, pos = buf[pos : pos + 4], pos + 4
        else:
            raise ValueError(f"unsupported wire type {wire}")
        out.append((number, wire, value))
    return out


# ONNX protobuf field numbers (onnx.proto3): the few this scan needs.
_MODEL_GRAPH: Final = 7
_GRAPH_NODE, _GRAPH_INITIALIZER, _GRAPH_SPARSE_INITIALIZER = 1, 5, 15
_NODE_ATTRIBUTE: Final = 5
_ATTR_T, _ATTR_G, _ATTR_TENSORS, _ATTR_GRAPHS = 5, 6, 10, 11
_TENSOR_NAME, _TENSOR_DATA_LOCATION, _DATA_LOCATION_EXTERNAL = 8, 14, 1
_SPARSE_VALUES: Final = 1


def _tensor_external(buf: bytes) -> str | None:
    """The tensor's name when it is stored as external data, else None."""
    name, external = "", False
    for number, _wire, value in _fields(buf):
        if number == _TENSOR_NAME:
            name = bytes(value).decode("utf-8", "replace")
        elif number == _TENSOR_DATA_LOCATION and value == _DATA_LOCATION_EXTERNAL:
            external = True
    return (name or "?") if external else None


def _graph_external(buf: bytes) -> str | None:
    """The first external tensor of a graph (initializers and node attributes, recursively)."""
    for number, _wire, value in _fields(buf):
        found: str | None = None
        if number == _GRAPH_INITIALIZER:
            found = _tensor_external(value)
        elif number == _GRAPH_SPARSE_INITIALIZER:
            found = next(
                (
                    _tensor_external(v)
                    for n, _w, v in _fields(value)
                    if n == _SPARSE_VALUES and _tensor_external(v)
                ),
                None,
            )
        elif number == _GRAPH_NODE:
            for n, _w, attribute in _fields(value):
                if n != _NODE_ATTRIBUTE:
                    continue
                for a, _aw, v in _fields(attribute):
                    if a in (_ATTR_T, _ATTR_TENSORS):
                        found = found or _tensor_external(v)
                    elif a in (_ATTR_G, _ATTR_GRAPHS):
                        found = found or _graph_external(v)
        if found:
            return found
    return None


def _external_tensor(onnx_bytes: bytes) -> str | None:
    """Name of a tensor kept outside the file (ONNX external data), None if self-contained."""
    try:
        for number, _wire, value in _fields(onnx_bytes):
            if number == _MODEL_GRAPH:
                return _graph_external(value)
    except (ValueError, IndexError):
        return None  # not parseable here; onnxruntime will say what is wrong
    return None


def corrector_from_bytes(
    onnx_bytes: bytes,
    sidecar_text: str,
    *,
    source: str,
    sidecar_source: str,
    wheel_radius_m: float,
) -> OnnxCorrector:
    """Build the onnxruntime corrector from the model's bytes and its sidecar's text."""
    try:
        data = json.loads(sidecar_text)
    except json.JSONDecodeError as err:
        raise ModelError(f"{sidecar_source}: not valid JSON: {err}") from err
    sidecar = Sidecar.from_dict(data, sidecar_source)
    corrector = OnnxCorrector(onnx_bytes, sidecar, source)
    if wheel_radius_m > 0:
        off = abs(sidecar.radius_m - wheel_radius_m) / wheel_radius_m
        if off > RADIUS_WARN_FRACTION:
            LOG.warning(
                "%s: model was trained on another car: its radius_m %.4f m is %.1f %% from "
                "wheel_radius_m %.4f m",
                source,
                sidecar.radius_m,
                100.0 * off,
                wheel_radius_m,
            )
    return corrector


# ---------------------------------------------------------------------------------------------
# numpy twins of the networks (torch's equations and parameter names), for parity tests


def _sigmoid(x: np.ndarray) -> np.ndarray:
    """Logistic function."""
    return 1.0 / (1.0 + np.exp(-x))


class NumpyNet(ABC):
    """A WhONet network in float64 numpy from torch-named weights; ``forward`` takes normalised x.

    Weight names are those of :mod:`whonetd.learn.nets` (``rnn.weight_ih_l0``, ..., ``head.weight``,
    ``head.bias``); subclasses implement the hidden state of the last step.
    """

    architecture: str = ""

    def __init__(self, weights: Mapping[str, np.ndarray]) -> None:
        """Keep float64 copies of the weights."""
        self.w = {k: np.asarray(v, dtype=np.float64) for k, v in weights.items()}

    @abstractmethod
    def hidden(self, x: np.ndarray) -> np.ndarray:
        """``x [B, T, F]`` -> last hidden state ``[B, H]``."""

    def forward(self, x: np.ndarray) -> np.ndarray:
        """``x [B, T, F]`` normalised -> ``[B]`` metres (the linear head on the last state,
        plus the linear skip on the last step's inputs where the weights have one)."""
        x = np.asarray(x, dtype=np.float64)
        out = self.hidden(x) @ self.w["head.weight"].T[:, 0] + self.w["head.bias"][0]
        if "skip.weight" in self.w:
            out = out + x[:, -1] @ self.w["skip.weight"][0]
        return out


class NumpyRnn(NumpyNet):
    """Elman RNN, tanh: ``h = tanh(W_ih x + b_ih + W_hh h + b_hh)``."""

    architecture = "rnn"

    def hidden(self, x: np.ndarray) -> np.ndarray:
        """Unroll over the steps, oldest first."""
        w = self.w
        h = np.zeros((x.shape[0], w["rnn.weight_hh_l0"].shape[0]))
        for t in range(x.shape[1]):
            h = np.tanh(
                x[:, t] @ w["rnn.weight_ih_l0"].T
                + w["rnn.bias_ih_l0"]
                + h @ w["rnn.weight_hh_l0"].T
                + w["rnn.bias_hh_l0"]
            )
        return h


class NumpyGru(NumpyNet):
    """GRU as torch defines it (gates r, z, n; reset applied after the recurrent product)."""

    architecture = "gru"

    def hidden(self, x: np.ndarray) -> np.ndarray:
        """Unroll over the steps, oldest first."""
        w = self.w
        hidden = w["rnn.weight_hh_l0"].shape[1]
        h = np.zeros((x.shape[0], hidden))
        for t in range(x.shape[1]):
            gi = x[:, t] @ w["rnn.weight_ih_l0"].T + w["rnn.bias_ih_l0"]
            gh = h @ w["rnn.weight_hh_l0"].T + w["rnn.bias_hh_l0"]
            i_r, i_z, i_n = np.split(gi, 3, axis=1)
            h_r, h_z, h_n = np.split(gh, 3, axis=1)
            r = _sigmoid(i_r + h_r)
            z = _sigmoid(i_z + h_z)
            n = np.tanh(i_n + r * h_n)
            h = (1.0 - z) * n + z * h
        return h


class NumpyLstm(NumpyNet):
    """LSTM as torch defines it (gates i, f, g, o)."""

    architecture = "lstm"

    def hidden(self, x: np.ndarray) -> np.ndarray:
        """Unroll over the steps, oldest first."""
        w = self.w
        hidden = w["rnn.weight_hh_l0"].shape[1]
        h = np.zeros((x.shape[0], hidden))
        c = np.zeros_like(h)
        for t in range(x.shape[1]):
            gates = (
                x[:, t] @ w["rnn.weight_ih_l0"].T
                + w["rnn.bias_ih_l0"]
                + h @ w["rnn.weight_hh_l0"].T
                + w["rnn.bias_hh_l0"]
            )
            i, f, g, o = np.split(gates, 4, axis=1)
            c = _sigmoid(f) * c + _sigmoid(i) * np.tanh(g)
            h = _sigmoid(o) * np.tanh(c)
        return h


class NumpyIdnn(NumpyNet):
    """Input delay network: one tanh layer on the flattened ``seq_len*40`` window."""

    architecture = "idnn"

    def hidden(self, x: np.ndarray) -> np.ndarray:
        """Flatten oldest-first and apply the hidden layer."""
        flat = x.reshape(x.shape[0], -1)
        return np.tanh(flat @ self.w["hidden.weight"].T + self.w["hidden.bias"])


NUMPY_NETS: Final[dict[str, type[NumpyNet]]] = {
    net.architecture: net for net in (NumpyRnn, NumpyGru, NumpyLstm, NumpyIdnn)
}


class NumpyCorrector:
    """The same corrector as :class:`OnnxCorrector` computed by a :class:`NumpyNet`."""

    name: str = CORRECTOR_WHONET

    def __init__(self, net: NumpyNet, sidecar: Sidecar) -> None:
        """Wrap ``net`` with the sidecar's normalisation."""
        self.net = net
        self.sidecar = sidecar
        self.seq_len = sidecar.seq_len
        self.radius_m: float | None = sidecar.radius_m
        self.target = sidecar.target
        self._normalise = Normaliser(sidecar.feature_min, sidecar.feature_max)

    def correct(self, steps: np.ndarray) -> float:
        """Metres to add for one ``[seq_len, 40]`` raw window."""
        _check_steps(steps, self.seq_len)
        unserved = _unserved(steps, self.sidecar)
        if unserved is not None:
            return unserved
        return float(self.net.forward(self._normalise(self.sidecar.inputs(steps))[None])[0])

    def correct_batch(self, x: np.ndarray) -> np.ndarray:
        """``[B, seq_len, 40]`` raw -> ``[B]`` metres."""
        y = self.net.forward(self._normalise(self.sidecar.inputs(x)))
        return _zero_unserved(x, y.astype(np.float32), self.sidecar)


def parameter_count(
    architecture: str,
    hidden_units: int,
    seq_len: int = 1,
    inputs: int = FEATURES,
    skip: bool = False,
) -> int:
    """Parameters as torch counts them (two bias vectors per recurrent gate).

    Keras' Table 2 counts one bias per gate (``reset_after=False`` GRU), so for the recurrent
    nets torch has ``gates * hidden_units`` more: RNN 1 gate, GRU 3, LSTM 4; IDNN (a
    ``seq_len*40``-input MLP) has none extra and matches Table 2 at ``seq_len = 1``.
    ``inputs`` per step: 40, plus the sidecar's named features; ``skip``: the linear skip's
    one weight per input.
    """
    h = hidden_units
    head = h + 1 + (inputs if skip else 0)
    gates = {"rnn": 1, "gru": 3, "lstm": 4}
    if architecture in gates:
        return gates[architecture] * (inputs * h + h * h + 2 * h) + head
    if architecture == "idnn":
        return (seq_len * inputs + 1) * h + head
    raise ValueError(f"unknown architecture {architecture!r}")
