"""TD-MPC2's replay buffer: transitions in order with their episode, sampled as sub-trajectories.

A sampled window of ``horizon`` steps never crosses from one episode into
the next, nor (once the buffer is full and wraps) through the oldest data.
"""

from __future__ import annotations

import numpy as np
import torch


class EpisodeBuffer:
    """Transitions kept in order with their episode, sampled as sub-trajectories that stay inside one episode."""

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, horizon: int, rng: np.random.Generator):
        self.obs = np.zeros((capacity, obs_dim), np.float32)  # obs before the action
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, action_dim), np.float32)
        self.reward = np.zeros((capacity, 1), np.float32)
        self.episode = np.zeros(capacity, np.int64)
        self.capacity, self.horizon, self.rng = capacity, horizon, rng
        self.size = 0
        self.head = 0

    def add(self, obs, action, reward, next_obs, episode: int) -> None:
        i = self.head
        self.obs[i], self.action[i], self.reward[i], self.next_obs[i], self.episode[i] = obs, action, reward, next_obs, episode
        self.head = (self.head + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``batch`` windows drawn from ``rng``: obs (H+1, B, obs_dim), action (H, B, action_dim), reward (H, B, 1)."""
        H = self.horizon
        starts = []
        while len(starts) < batch:
            idx = self.rng.integers(0, self.size, size=2 * batch)
            if self.size == self.capacity:  # the oldest data starts at head; a window must not wrap through it
                offset = (idx - self.head) % self.capacity
                ok = offset + H <= self.capacity - 1
            else:
                ok = idx + H <= self.size - 1
            idx = idx[ok]
            window = (idx[:, None] + np.arange(H)[None, :]) % self.capacity
            same = (self.episode[window] == self.episode[idx][:, None]).all(axis=1)
            starts.extend(idx[same].tolist())
        starts = np.asarray(starts[:batch])
        window = (starts[:, None] + np.arange(H)[None, :]) % self.capacity  # (B, H)
        obs = np.concatenate([self.obs[window], self.next_obs[window[:, -1:]]], axis=1)  # (B, H+1, n)
        return (torch.as_tensor(obs).transpose(0, 1).contiguous(), torch.as_tensor(self.action[window]).transpose(0, 1).contiguous(),
                torch.as_tensor(self.reward[window]).transpose(0, 1).contiguous())
