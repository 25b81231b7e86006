"""The torch training loop: Adamax on MAE with the paper's Table 3 settings, early stopping."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Final

import numpy as np

from whonetd.learn.linear import LinearFit

LEARNING_RATE: Final = 0.0007  # Adamax, Table 3
BATCH_SIZE: Final = 128  # Table 3
DROPOUT: Final = 0.05  # Table 3
HIDDEN_UNITS: Final = 72  # Table 3


@dataclass
class TrainResult:
    """Trained weights and what happened on the way."""

    weights: dict[str, np.ndarray]
    parameters: int
    best_epoch: int
    epochs_run: int
    train_mae_m: float
    val_mae_m: float | None
    history: list[tuple[float, float | None]] = field(default_factory=list)


def train_model(
    x_train: np.ndarray,
    y_train: np.ndarray,
    x_val: np.ndarray | None = None,
    y_val: np.ndarray | None = None,
    *,
    architecture: str = "rnn",
    hidden_units: int = HIDDEN_UNITS,
    epochs: int = 200,
    patience: int = 25,
    seed: int = 0,
    batch_size: int = BATCH_SIZE,
    learning_rate: float = LEARNING_RATE,
    dropout: float = DROPOUT,
    progress: bool = True,
    train_groups: np.ndarray | None = None,
    val_groups: np.ndarray | None = None,
    linear: LinearFit | None = None,
) -> TrainResult:
    """Adamax on MAE over normalised windows ``[M, seq_len, F]``; early stop on val MAE.

    With ``train_groups`` (``(G, K)`` window indices, :func:`whonetd.learn.windows.label_groups`)
    the loss is on each group's summed output against its summed label, and so is the
    validation score with ``val_groups``; the MAEs reported are per group then.
    With ``linear`` the network has that fit as a frozen skip and starts from it alone (head
    weights zero, its bias the fit's): epoch 0 is the linear part, and an epoch is kept only
    where the network's addition to it scores better.
    Deterministic for a seed: seeded init and shuffling, deterministic algorithms, one thread.
    Returns the weights of the epoch with the best validation MAE (training MAE without val).
    """
    import torch
    from tqdm import tqdm

    from whonetd.learn.nets import WhoNet

    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)
    seq_len = x_train.shape[1]
    net = WhoNet(
        architecture,
        hidden_units,
        seq_len,
        dropout,
        inputs=x_train.shape[-1],
        skip=linear is not None,
    )
    if linear is not None and net.skip is not None:
        with torch.no_grad():
            net.skip.weight.copy_(torch.from_numpy(linear.weight.reshape(1, -1)))
            net.head.weight.zero_()
            net.head.bias.fill_(linear.bias)
        net.skip.weight.requires_grad_(False)
    opt = torch.optim.Adamax([p for p in net.parameters() if p.requires_grad], lr=learning_rate)
    xt = torch.from_numpy(np.ascontiguousarray(x_train, dtype=np.float32))
    yt = torch.from_numpy(np.ascontiguousarray(y_train, dtype=np.float32)).reshape(-1, 1)
    has_val = x_val is not None and y_val is not None and len(x_val) > 0
    xv = torch.from_numpy(np.ascontiguousarray(x_val, dtype=np.float32)) if has_val else None
    yv = (
        torch.from_numpy(np.ascontiguousarray(y_val, dtype=np.float32)).reshape(-1, 1)
        if has_val
        else None
    )
    gen = torch.Generator().manual_seed(seed)
    k = 1 if train_groups is None else train_groups.shape[1]
    tg = torch.from_numpy(
        np.arange(len(xt)).reshape(-1, 1) if train_groups is None else train_groups
    )
    vg = None
    if xv is not None:
        vg = torch.from_numpy(
            np.arange(len(xv)).reshape(-1, 1) if val_groups is None else val_groups
        )

    def summed(x: torch.Tensor, y: torch.Tensor, g: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Output and label summed over each group of windows."""
        flat = g.reshape(-1)
        out = net(x[flat]).reshape(g.shape).sum(dim=1, keepdim=True)
        return out, y[flat].reshape(g.shape).sum(dim=1, keepdim=True)

    def mae(x: torch.Tensor, y: torch.Tensor, g: torch.Tensor) -> float:
        net.eval()
        with torch.no_grad():
            out, want = summed(x, y, g)
            value = float(torch.mean(torch.abs(out - want)))
        net.train()
        return value

    best = math.inf
    if linear is not None:  # the linear part alone is the score to beat
        best = (
            mae(xv, yv, vg)
            if xv is not None and yv is not None and vg is not None
            else mae(xt, yt, tg)
        )
    best_state = {k: v.clone() for k, v in net.state_dict().items()}
    best_epoch = 0
    history: list[tuple[float, float | None]] = []
    bar = tqdm(range(1, epochs + 1), desc="whonet-train", unit="epoch", disable=not progress)
    epoch = 0
    for epoch in bar:
        net.train()
        perm = torch.randperm(len(tg), generator=gen)
        step = max(1, batch_size // k)  # about batch_size windows a step
        for start in range(0, len(tg), step):
            out, want = summed(xt, yt, tg[perm[start : start + step]])
            opt.zero_grad()
            loss = torch.mean(torch.abs(out - want))
            loss.backward()
            opt.step()
        train_mae = mae(xt, yt, tg)
        val_mae = mae(xv, yv, vg) if xv is not None and yv is not None and vg is not None else None
        history.append((train_mae, val_mae))
        score = val_mae if val_mae is not None else train_mae
        if score < best - 1e-6:
            best, best_epoch = score, epoch
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
        bar.set_postfix(train=f"{train_mae:.4f}", val="-" if val_mae is None else f"{val_mae:.4f}")
        if epoch - best_epoch >= patience:
            break
    bar.close()
    net.load_state_dict(best_state)
    train_mae = mae(xt, yt, tg)
    val_mae = mae(xv, yv, vg) if xv is not None and yv is not None and vg is not None else None
    return TrainResult(
        weights=net.numpy_weights(),
        parameters=net.parameter_count(),
        best_epoch=best_epoch,
        epochs_run=epoch,
        train_mae_m=train_mae,
        val_mae_m=val_mae,
        history=history,
    )
