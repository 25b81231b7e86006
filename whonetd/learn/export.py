"""The model pair on disk: a self-contained ONNX graph built from the weights, and its sidecar.

The ONNX graph is built directly from the trained weights with the ``onnx`` helper API
(``RNN``/``GRU``/``LSTM`` or ``Gemm`` operators), not through torch's exporter: it needs no
onnxscript, works offline, and the same weights always give the same bytes.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final

import numpy as np

from whonetd.core.model import (
    ARCHITECTURES,
    INPUT_NAME,
    OUTPUT_NAME,
    Sidecar,
    sidecar_path,
)

OPSET: Final = 17
IR_VERSION: Final = 8  # readable by every onnxruntime since 1.10
_GRU_TORCH_TO_ONNX: Final = (1, 0, 2)  # torch gates r, z, n -> ONNX z, r, h
_LSTM_TORCH_TO_ONNX: Final = (0, 3, 1, 2)  # torch gates i, f, g, o -> ONNX i, o, f, c


def _reorder(w: np.ndarray, order: Sequence[int]) -> np.ndarray:
    """Reorder the gate blocks stacked on axis 0."""
    blocks = np.split(w, len(order), axis=0)
    return np.concatenate([blocks[i] for i in order], axis=0)


def onnx_model_bytes(weights: dict[str, np.ndarray], architecture: str, seq_len: int) -> bytes:
    """Self-contained ONNX: float32 ``wheels [batch, seq_len, F]`` -> ``correction [batch, 1]``.

    F, the inputs per step (40 wheel samples and any named features), is the weights' own;
    a ``skip.weight`` adds its linear term of the last step's inputs to the head.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    if architecture not in ARCHITECTURES:
        raise ValueError(f"architecture must be one of {ARCHITECTURES}, got {architecture!r}")
    w = {k: np.asarray(v, dtype=np.float32) for k, v in weights.items()}
    inits: list[Any] = []
    nodes: list[Any] = []

    def init(name: str, value: np.ndarray) -> str:
        inits.append(numpy_helper.from_array(np.ascontiguousarray(value), name))
        return name

    if architecture == "idnn":
        width = w["hidden.weight"].shape[1] // seq_len
        nodes.append(helper.make_node("Flatten", [INPUT_NAME], ["flat"], axis=1))
        nodes.append(
            helper.make_node(
                "Gemm",
                ["flat", init("hidden_W", w["hidden.weight"]), init("hidden_B", w["hidden.bias"])],
                ["pre"],
                transB=1,
            )
        )
        nodes.append(helper.make_node("Tanh", ["pre"], ["h"]))
    else:
        hidden = w["rnn.weight_hh_l0"].shape[1]
        wi, wh = w["rnn.weight_ih_l0"], w["rnn.weight_hh_l0"]
        width = wi.shape[1]
        bi, bh = w["rnn.bias_ih_l0"], w["rnn.bias_hh_l0"]
        attrs: dict[str, Any] = {"hidden_size": hidden}
        if architecture == "gru":
            order: Sequence[int] = _GRU_TORCH_TO_ONNX
            attrs["linear_before_reset"] = 1
        elif architecture == "lstm":
            order = _LSTM_TORCH_TO_ONNX
        else:
            order = (0,)
        wi, wh, bi, bh = (_reorder(a, order) for a in (wi, wh, bi, bh))
        op = {"rnn": "RNN", "gru": "GRU", "lstm": "LSTM"}[architecture]
        nodes.append(helper.make_node("Transpose", [INPUT_NAME], ["steps"], perm=[1, 0, 2]))
        nodes.append(
            helper.make_node(
                op,
                [
                    "steps",
                    init("W", wi[None]),
                    init("R", wh[None]),
                    init("B", np.concatenate([bi, bh])[None]),
                ],
                ["", "h_last"],
                **attrs,
            )
        )
        nodes.append(
            helper.make_node("Squeeze", ["h_last", init("axis0", np.array([0], np.int64))], ["h"])
        )
    skip = "skip.weight" in w
    head_out = "head" if skip else OUTPUT_NAME
    nodes.append(
        helper.make_node(
            "Gemm",
            ["h", init("head_W", w["head.weight"]), init("head_B", w["head.bias"])],
            [head_out],
            transB=1,
        )
    )
    if skip:  # the linear part on the last step's inputs, added to the head
        last = init("last_step", np.array([seq_len - 1], np.int64))
        nodes.append(helper.make_node("Gather", [INPUT_NAME, last], ["last3"], axis=1))
        axis1 = init("axis1", np.array([1], np.int64))
        nodes.append(helper.make_node("Squeeze", ["last3", axis1], ["last"]))
        nodes.append(
            helper.make_node("MatMul", ["last", init("skip_W", w["skip.weight"].T)], ["lin"])
        )
        nodes.append(helper.make_node("Add", ["head", "lin"], [OUTPUT_NAME]))
    graph = helper.make_graph(
        nodes,
        f"whonet_{architecture}",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["batch", seq_len, width])],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["batch", 1])],
        inits,
    )
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name="whonetd",
        doc_string="WhONet: metres to add to the physics displacement of the last second",
    )
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model)
    return model.SerializeToString()


def export_onnx(
    weights: dict[str, np.ndarray], path: Path, *, architecture: str, seq_len: int
) -> int:
    """Write the self-contained ONNX file; return its size in bytes."""
    data = onnx_model_bytes(weights, architecture, seq_len)
    path.write_bytes(data)
    return len(data)


def write_sidecar(path: Path, sidecar: Sidecar) -> None:
    """Write ``MODEL.json`` (indented, newline-terminated) beside ``MODEL.onnx``."""
    sidecar_path(path).write_text(json.dumps(sidecar.to_dict(), indent=2) + "\n", encoding="utf-8")


def utc_now_iso() -> str:
    """Current UTC time, ISO 8601 to the second with a Z (the sidecar's ``created``)."""
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
