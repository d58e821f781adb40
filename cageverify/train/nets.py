"""Actor and critic networks of the paper (PAPER.md, Table 1).

* deep actor: 3 feed-forward layers of 50 (ReLU), an LSTM of 16, a tanh action;
  it reads a window of the last ``seq_len`` observations from a zero state
  (the paper's "cell state reset between updates"), at training and at run time;
* shallow actor: one hidden layer of 50, no LSTM, reads the current observation;
* critic: one hidden layer of 50 on (observation, action), then Q.

Observations are scaled by :data:`OBS_SCALE` before the first layer; the scale
is part of the exported policy card.
"""

from __future__ import annotations

import torch
from torch import nn

#: divides [v, v_dot, v_rel, TH] before the first layer: m/s, m/s^2, m/s, s
OBS_SCALE = (40.0, 5.0, 10.0, 5.0)


class Actor(nn.Module):
    obs_scale: torch.Tensor

    def __init__(self, architecture: str = "deep", hidden: int = 50, lstm_units: int = 16) -> None:
        super().__init__()
        self.architecture = architecture
        self.register_buffer("obs_scale", torch.tensor(OBS_SCALE, dtype=torch.float32))
        if architecture == "deep":
            self.ff = nn.Sequential(nn.Linear(4, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                    nn.Linear(hidden, hidden), nn.ReLU())
            self.lstm: nn.LSTM | None = nn.LSTM(hidden, lstm_units, batch_first=True)
            self.head = nn.Linear(lstm_units, 1)
        elif architecture == "shallow":
            self.ff = nn.Sequential(nn.Linear(4, hidden), nn.ReLU())
            self.lstm = None
            self.head = nn.Linear(hidden, 1)
        else:
            raise ValueError(f"unknown architecture {architecture!r}")
        # small final weights, as in DDPG (Lillicrap et al. 2015), so early actions are near 0
        nn.init.uniform_(self.head.weight, -3e-3, 3e-3)
        nn.init.uniform_(self.head.bias, -3e-3, 3e-3)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs``: (B, T, 4) windows (T = 1 for shallow). Returns (B, T) actions in [-1, 1],
        the action at step t computed from the window's observations up to t."""
        x = self.ff(obs / self.obs_scale)
        if self.lstm is not None:
            x, _ = self.lstm(x)  # zero initial state: reset per window
        return torch.tanh(self.head(x)).squeeze(-1)


class Critic(nn.Module):
    obs_scale: torch.Tensor

    def __init__(self, hidden: int = 50) -> None:
        super().__init__()
        self.register_buffer("obs_scale", torch.tensor(OBS_SCALE, dtype=torch.float32))
        self.net = nn.Sequential(nn.Linear(5, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``obs`` (..., 4), ``action`` (...) -> Q (...)."""
        x = torch.cat([obs / self.obs_scale, action.unsqueeze(-1)], dim=-1)
        return self.net(x).squeeze(-1)
