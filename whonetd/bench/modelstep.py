"""The cost of one WhONet step: onnxruntime, and the numpy twin read back from the ONNX file.

The inputs are real ``[seq_len, 40]`` windows taken from the drive. Without a shipped model
the step of a random-weight network of the shipped recipe's shape is timed instead.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

import can
import numpy as np

from whonetd.config import Config
from whonetd.core.model import (
    FEATURES,
    Corrector,
    NumpyCorrector,
    OnnxCorrector,
    PhysicsOnly,
    Sidecar,
)
from whonetd.core.pipeline import Observer
from whonetd.core.window import ClosedSecond
from whonetd.run.app import build_pipeline

#: Model step calls timed before the timed ones (caches, lazy allocations).
MODEL_WARMUP_CALLS: Final = 50
#: Stand-in network when no model is shipped: the shipped recipe's architecture.
STANDIN_ARCH: Final = ("rnn", 72, 2)
#: ONNX gate blocks back to torch order (inverse of whonetd.learn.export's torch -> ONNX order).
_ONNX_TO_TORCH: Final = {"rnn": (0,), "gru": (1, 0, 2), "lstm": (0, 2, 3, 1)}


class _SecondsSeen(Observer):
    """Pipeline observer keeping the model inputs of the drive's closed seconds."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.steps: list[np.ndarray] = []

    def on_second(self, second: ClosedSecond, heading_deg: float) -> None:
        """Keep a copy of a valid second's ``[seq_len, 40]`` input."""
        if second.valid and second.steps is not None and len(self.steps) < self.limit:
            self.steps.append(np.array(second.steps, dtype=np.float32))


def drive_windows(
    frames: Sequence[can.Message], config: Config, seq_len: int, limit: int
) -> list[np.ndarray]:
    """Real ``[seq_len, 40]`` model inputs taken from the drive (raw rad/s)."""
    seen = _SecondsSeen(limit)
    standin = PhysicsOnly()
    standin.seq_len = seq_len
    pipeline = build_pipeline(config, corrector=standin, observer=seen)
    for msg in frames:
        pipeline.feed(msg)
        if len(seen.steps) >= limit:
            break
    return seen.steps


def standin_corrector(
    wheel_radius_m: float,
) -> tuple[OnnxCorrector, NumpyCorrector, dict[str, Any]]:
    """A random-weight network of the shipped recipe's shape and its numpy twin (step cost)."""
    from whonetd.core.model import NUMPY_NETS
    from whonetd.learn.export import onnx_model_bytes  # needs the onnx package

    arch, hidden, seq_len = STANDIN_ARCH
    rng = np.random.default_rng(0)
    weights = {
        "rnn.weight_ih_l0": rng.normal(0, 0.1, (hidden, FEATURES)),
        "rnn.weight_hh_l0": rng.normal(0, 0.1, (hidden, hidden)),
        "rnn.bias_ih_l0": np.zeros(hidden),
        "rnn.bias_hh_l0": np.zeros(hidden),
        "head.weight": rng.normal(0, 0.1, (1, hidden)),
        "head.bias": np.zeros(1),
    }
    sidecar = Sidecar(
        seq_len=seq_len,
        radius_m=wheel_radius_m,
        feature_min=np.zeros(FEATURES, np.float32),
        feature_max=np.full(FEATURES, 150.0, np.float32),
        architecture=arch,
        hidden_units=hidden,
    )
    onnx_bytes = onnx_model_bytes(weights, arch, seq_len)
    note = {"source": "stand-in", "architecture": arch, "hidden_units": hidden, "seq_len": seq_len}
    twin = NumpyCorrector(NUMPY_NETS[arch](weights), sidecar)
    return OnnxCorrector(onnx_bytes, sidecar, "stand-in"), twin, note


def numpy_twin(model_path: Path, sidecar: Sidecar) -> NumpyCorrector:
    """The numpy twin of an ONNX model, weights read back from its initializers (needs onnx)."""
    import onnx
    from onnx import numpy_helper

    from whonetd.core.model import NUMPY_NETS

    graph = onnx.load_from_string(model_path.read_bytes()).graph
    init = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    arch = sidecar.architecture
    weights = {"head.weight": init["head_W"], "head.bias": init["head_B"]}
    if arch == "idnn":
        weights["hidden.weight"] = init["hidden_W"]
        weights["hidden.bias"] = init["hidden_B"]
    else:
        order = _ONNX_TO_TORCH[arch]

        def torch_order(w: np.ndarray) -> np.ndarray:
            blocks = np.split(w, len(order), axis=0)
            return np.concatenate([blocks[i] for i in order], axis=0)

        bias = init["B"][0]
        half = len(bias) // 2
        weights["rnn.weight_ih_l0"] = torch_order(init["W"][0])
        weights["rnn.weight_hh_l0"] = torch_order(init["R"][0])
        weights["rnn.bias_ih_l0"] = torch_order(bias[:half])
        weights["rnn.bias_hh_l0"] = torch_order(bias[half:])
    if "skip_W" in init:  # the linear part (whonetd.learn.export)
        weights["skip.weight"] = init["skip_W"].T
    return NumpyCorrector(NUMPY_NETS[arch](weights), sidecar)


def step_times_us(corrector: Corrector, windows: Sequence[np.ndarray], calls: int) -> np.ndarray:
    """Wall time of each ``correct()`` call (µs), cycling through the drive's windows."""
    for i in range(MODEL_WARMUP_CALLS):
        corrector.correct(windows[i % len(windows)])
    out = np.empty(calls)
    clock = time.perf_counter_ns
    for i in range(calls):
        steps = windows[i % len(windows)]
        t0 = clock()
        corrector.correct(steps)
        out[i] = (clock() - t0) / 1000.0
    return out


def model_step(
    frames: Sequence[can.Message], config: Config, corrector: Corrector, calls: int
) -> dict[str, Any]:
    """Median µs of one WhONet step through onnxruntime, and of its numpy twin."""
    note: dict[str, Any]
    twin: NumpyCorrector | None = None
    twin_reason: str | None = None
    if isinstance(corrector, OnnxCorrector):
        onnx_corrector = corrector
        note = {"source": "model", "path": str(config.model)}
        try:
            twin = numpy_twin(Path(str(config.model)), corrector.sidecar)
        except (ImportError, KeyError, ValueError) as err:
            twin_reason = f"numpy twin unavailable: {err}"
    else:
        try:
            onnx_corrector, twin, note = standin_corrector(config.vehicle.wheel_radius_m)
        except ImportError as err:
            return {"onnx_us": None, "reason": f"no model, and no onnx for a stand-in: {err}"}
        note["reason"] = (
            "no shipped model: the step cost of a random-weight network of the shipped "
            "recipe's shape (tools/train_shipped_model.sh)"
        )
    sidecar = onnx_corrector.sidecar
    windows = drive_windows(frames, config, sidecar.seq_len, 200)
    if not windows:
        windows = [np.full((sidecar.seq_len, FEATURES), 50.0, np.float32)]
    onnx_us = step_times_us(onnx_corrector, windows, calls)
    out: dict[str, Any] = {
        **note,
        "architecture": sidecar.architecture,
        "hidden_units": sidecar.hidden_units,
        "seq_len": sidecar.seq_len,
        "calls": calls,
        "windows_from_drive": len(windows),
        "onnx_us": float(np.median(onnx_us)),
        "onnx_p99_us": float(np.percentile(onnx_us, 99)),
        "numpy_us": None,
    }
    if twin is None:
        out["numpy_reason"] = twin_reason
    else:
        numpy_us = step_times_us(twin, windows, calls)
        out["numpy_us"] = float(np.median(numpy_us))
        out["numpy_p99_us"] = float(np.percentile(numpy_us, 99))
        out["numpy_max_abs_diff_m"] = max(
            abs(onnx_corrector.correct(w) - twin.correct(w)) for w in windows
        )
    return out
