"""Replay memory of consecutive steps, one ring buffer per parallel episode stream.

The LSTM actor learns from windows of ``seq_len`` consecutive steps of one
episode: a window never crosses an episode boundary, so a reset is never
learnt as a transition (a terminal step can only be a window's last).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Batch(NamedTuple):
    obs: np.ndarray  # (B, L, 4)
    action: np.ndarray  # (B, L)
    reward: np.ndarray  # (B, L)
    next_obs: np.ndarray  # (B, L, 4)
    terminal: np.ndarray  # (B, L) 1.0 where the step ended in a collision


class SequenceReplay:
    def __init__(self, num_streams: int, capacity: int, seq_len: int) -> None:
        self.n = num_streams
        self.cap = max(seq_len + 1, capacity // num_streams)
        self.L = seq_len
        self.obs = np.zeros((self.n, self.cap, 4), np.float32)
        self.next_obs = np.zeros((self.n, self.cap, 4), np.float32)
        self.action = np.zeros((self.n, self.cap), np.float32)
        self.reward = np.zeros((self.n, self.cap), np.float32)
        self.terminal = np.zeros((self.n, self.cap), np.float32)
        self.episode = np.full((self.n, self.cap), -1, np.int64)
        self.head = np.zeros(self.n, np.int64)  # next slot to write
        self.count = np.zeros(self.n, np.int64)  # slots filled

    def add(self, streams: np.ndarray, obs: np.ndarray, action: np.ndarray, reward: np.ndarray,
            next_obs: np.ndarray, terminal: np.ndarray, episode: np.ndarray) -> None:
        """One step for each stream in ``streams`` (an index array)."""
        h = self.head[streams]
        self.obs[streams, h] = obs
        self.next_obs[streams, h] = next_obs
        self.action[streams, h] = action
        self.reward[streams, h] = reward
        self.terminal[streams, h] = terminal
        self.episode[streams, h] = episode
        self.head[streams] = (h + 1) % self.cap
        self.count[streams] = np.minimum(self.count[streams] + 1, self.cap)

    def __len__(self) -> int:
        return int(self.count.sum())

    def sample(self, rng: np.random.Generator, batch: int) -> Batch:
        """``batch`` windows of ``seq_len`` steps, uniformly over valid windows."""
        if self.count.max() < self.L:
            raise ValueError("not enough steps in the replay memory for one window")
        env = np.empty(batch, np.int64)
        start = np.empty(batch, np.int64)
        got = 0
        while got < batch:
            k = 2 * (batch - got)
            e = rng.integers(0, self.n, k)
            cnt = self.count[e]
            ok = cnt >= self.L
            e, cnt = e[ok], cnt[ok]
            # oldest filled slot of the stream, then an offset leaving room for the window
            oldest = np.where(cnt < self.cap, 0, self.head[e])
            off = (rng.random(e.size) * (cnt - self.L + 1)).astype(np.int64)
            s = (oldest + off) % self.cap
            last = (s + self.L - 1) % self.cap
            same = self.episode[e, s] == self.episode[e, last]
            e, s = e[same], s[same]
            take = min(e.size, batch - got)
            env[got:got + take], start[got:got + take] = e[:take], s[:take]
            got += take
        idx = (start[:, None] + np.arange(self.L)[None, :]) % self.cap
        rows = env[:, None]
        return Batch(self.obs[rows, idx], self.action[rows, idx], self.reward[rows, idx],
                     self.next_obs[rows, idx], self.terminal[rows, idx])

    def state(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in ("obs", "next_obs", "action", "reward", "terminal", "episode",
                                              "head", "count")}

    def load_state(self, st: dict[str, np.ndarray]) -> None:
        for k, v in st.items():
            getattr(self, k)[...] = v
