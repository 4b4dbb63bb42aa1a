"""stable-baselines3 PPO and SAC on the same environments: external reference points."""

from __future__ import annotations

import time

from rl_eval.algos.ppo import EpochLog


def train_sb3(algo: str, env, total_timesteps: int, seed: int, on_log=None, holder=None, log_every: int = 1024):
    """Train SB3 ``sb3_ppo`` or ``sb3_sac`` (MlpPolicy, SB3 defaults except PPO's n_steps=1024)."""
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.callbacks import BaseCallback

    if algo == "sb3_ppo":
        model = PPO("MlpPolicy", env, n_steps=1024, batch_size=128, n_epochs=8, seed=seed, device="cpu", verbose=0)
    elif algo == "sb3_sac":
        model = SAC("MlpPolicy", env, learning_starts=1000, seed=seed, device="cpu", verbose=0)
    else:
        raise ValueError(f"unknown SB3 algorithm {algo!r}; expected sb3_ppo or sb3_sac")

    class _Curve(BaseCallback):
        def __init__(self):
            super().__init__()
            self.t0 = time.time()
            self.epoch = 0

        def _on_step(self) -> bool:
            if self.num_timesteps % log_every == 0 and on_log is not None:
                if holder is not None:
                    holder["policy"] = lambda o: model.predict(o, deterministic=True)[0]
                on_log(EpochLog(self.num_timesteps, self.epoch, self.num_timesteps / (time.time() - self.t0), None, None,
                                0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0))
                self.epoch += 1
            return True

    import torch

    torch.set_num_threads(1)
    model.learn(total_timesteps=total_timesteps, callback=_Curve())
    return model
