"""The WhONet networks in torch (Table 3): only the trainer imports this module.

One recurrent layer (``nn.RNN`` tanh, ``nn.GRU`` or ``nn.LSTM``) or, for the IDNN, one tanh
layer on the flattened ``seq_len*40`` window; dropout 0.05 on the hidden output; a linear
head to one output (metres, linear as in contract section 6, not the paper's sigmoid).
With ``skip``, a linear term of the last step's inputs is added to the head (the linear
part, :mod:`whonetd.learn.linear`). Parameter names match
:class:`whonetd.core.model.NumpyNet` (``rnn.*``, ``hidden.*``, ``head.*``, ``skip.*``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Final

import numpy as np
import torch
from torch import nn

from whonetd.core.layout import FEATURES
from whonetd.core.model import ARCHITECTURES

DEFAULT_HIDDEN: Final = 72
DEFAULT_DROPOUT: Final = 0.05

_RECURRENT: Final[dict[str, Callable[..., nn.RNNBase]]] = {
    "rnn": nn.RNN,
    "gru": nn.GRU,
    "lstm": nn.LSTM,
}


class WhoNet(nn.Module):
    """``[B, seq_len, F]`` normalised inputs (40 wheel speeds, then named features) -> ``[B, 1]``
    metres to add to physics."""

    def __init__(
        self,
        architecture: str = "rnn",
        hidden_units: int = DEFAULT_HIDDEN,
        seq_len: int = 2,
        dropout: float = DEFAULT_DROPOUT,
        inputs: int = FEATURES,
        skip: bool = False,
    ) -> None:
        """Build one hidden layer of ``hidden_units`` on ``inputs`` per step, the head, and
        with ``skip`` a bias-free linear term of the last step's inputs."""
        super().__init__()
        if architecture not in ARCHITECTURES:
            raise ValueError(f"architecture must be one of {ARCHITECTURES}, got {architecture!r}")
        self.architecture = architecture
        self.hidden_units = hidden_units
        self.seq_len = seq_len
        if architecture == "idnn":
            self.hidden = nn.Linear(seq_len * inputs, hidden_units)
        elif architecture == "rnn":
            self.rnn: nn.RNNBase = nn.RNN(
                inputs, hidden_units, batch_first=True, nonlinearity="tanh"
            )
        else:
            self.rnn = _RECURRENT[architecture](inputs, hidden_units, batch_first=True)
        self.dropout = nn.Dropout(dropout)
        self.head = nn.Linear(hidden_units, 1)
        self.skip = nn.Linear(inputs, 1, bias=False) if skip else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The last step's hidden state through dropout and the head, plus the skip."""
        if self.architecture == "idnn":
            h = torch.tanh(self.hidden(x.reshape(x.shape[0], -1)))
        else:
            out, _ = self.rnn(x)
            h = out[:, -1]
        out = self.head(self.dropout(h))
        if self.skip is not None:
            out = out + self.skip(x[:, -1])
        return out

    def parameter_count(self) -> int:
        """Parameters as torch counts them, the fitted (frozen) skip included."""
        return sum(p.numel() for p in self.parameters())

    def numpy_weights(self) -> dict[str, np.ndarray]:
        """The weights as float32 numpy arrays under their torch names."""
        return {
            k: v.detach().cpu().numpy().astype(np.float32) for k, v in self.state_dict().items()
        }
