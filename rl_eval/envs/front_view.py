"""The paper's camera input, approximated: a front view cropped from highway-env's rendering.

highway-env has no 3-D camera; its top-down ``rgb_array`` rendering (centred on the ego car) is
rotated so the car points up and a ``width x height`` window ahead of it is cut out (the paper's
input is 160 x 80 RGB). The observation is that image (channels first, in [0, 1]) flattened,
followed by the speed (the paper: "the network receives the speed v and combines it with CNN's
output"), so our PPO's flat buffers carry it unchanged; :class:`rl_eval.algos.cnn.ResidualCNN`
splits it again.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class FrontViewObservation(gym.ObservationWrapper):
    def __init__(self, env: gym.Env, width: int = 160, height: int = 80, metres_ahead: float = 30.0) -> None:
        super().__init__(env)
        if env.unwrapped.render_mode != "rgb_array":
            raise ValueError("FrontViewObservation needs the env made with render_mode='rgb_array'")
        self.width, self.height = width, height
        self.metres_ahead = metres_ahead
        self.image_shape = (3, height, width)
        n = 3 * height * width + 1
        self.observation_space = gym.spaces.Box(0.0, np.inf, shape=(n,), dtype=np.float32)

    def observation(self, obs: np.ndarray) -> np.ndarray:
        u = self.env.unwrapped
        frame = u.render()  # (H, W, 3), ego at the centre, highway-env's scaling px/m
        H, W = frame.shape[:2]
        scale = float(u.config.get("scaling", 5.5))
        px_per_row = self.metres_ahead * scale / self.height
        h = u.vehicle.heading
        fwd = np.array([np.cos(h), np.sin(h)])  # world x/y -> screen x/y (y down, as highway-env draws)
        left = np.array([np.sin(h), -np.cos(h)])
        rows = (np.arange(self.height)[::-1] + 0.5) * px_per_row  # top row = furthest ahead
        cols = (np.arange(self.width) - self.width / 2 + 0.5) * px_per_row
        cx, cy = W / 2, H / 2
        xs = cx + rows[:, None] * fwd[0] - cols[None, :] * left[0]
        ys = cy + rows[:, None] * fwd[1] - cols[None, :] * left[1]
        xi = np.clip(xs.astype(int), 0, W - 1)
        yi = np.clip(ys.astype(int), 0, H - 1)
        img = frame[yi, xi].astype(np.float32) / 255.0  # (h, w, 3)
        speed = np.array([u.vehicle.speed / u.task.reward.s_max_mps], dtype=np.float32)
        return np.concatenate([img.transpose(2, 0, 1).ravel(), speed])
