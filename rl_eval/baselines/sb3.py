"""stable-baselines3 PPO and SAC on the same environments: external reference points."""

from __future__ import annotations

import time

from rl_eval.algos.callbacks import Callback
from rl_eval.algos.ppo import RolloutLog


class SB3Learner:
    """An SB3 model as the ``learner`` our callbacks get: ``policy()`` is its deterministic ``predict``, whatever
    is asked (the SB3 baselines' learning curve always was)."""

    def __init__(self, model) -> None:
        self.model = model

    def policy(self, deterministic: bool = True, seed: int = 0):
        model = self.model
        return lambda o: model.predict(o, deterministic=True)[0]


def train_sb3(
    algo: str,
    env,
    total_timesteps: int,
    seed: int,
    callback: Callback | None = None,
    log_every: int = 1024,
    n_steps: int = 1024,
    batch_size: int = 128,
    n_epochs: int = 8,
):
    """Train SB3 ``sb3_ppo`` or ``sb3_sac`` (MlpPolicy, SB3 defaults otherwise).

    PPO collects ``n_steps`` per rollout, as our PPO's ``num_steps``: SB3 trains whole rollouts, so the
    budget is kept only when it is a multiple of ``n_steps`` (the experiment checks that it is).
    ``callback`` gets our hooks every ``log_every`` env steps (an "epoch"), whatever SB3's own rollouts are.
    """
    from nli_taxonomy.extras import require_extra

    require_extra("rl", what="the stable-baselines3 baselines", modules=("stable_baselines3",))
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.callbacks import BaseCallback

    if algo == "sb3_ppo":
        if total_timesteps % n_steps:
            raise ValueError(f"sb3_ppo: total_timesteps ({total_timesteps}) must be a multiple of n_steps ({n_steps})")
        model = PPO(
            "MlpPolicy",
            env,
            n_steps=n_steps,
            batch_size=batch_size,
            n_epochs=n_epochs,
            seed=seed,
            device="cpu",
            verbose=0,
        )
    elif algo == "sb3_sac":
        model = SAC("MlpPolicy", env, learning_starts=1000, seed=seed, device="cpu", verbose=0)
    else:
        raise ValueError(f"unknown SB3 algorithm {algo!r}; expected sb3_ppo or sb3_sac")

    hooks = callback or Callback()

    class _Hooks(BaseCallback):
        """SB3's callback protocol calling ours: an epoch ends every log_every env steps."""

        def __init__(self):
            super().__init__()
            self.t0 = time.time()
            self.epoch = 0

        def _on_training_start(self) -> None:
            hooks.on_training_start(SB3Learner(model))
            hooks.on_rollout_start(0)

        def _on_step(self) -> bool:
            if self.num_timesteps % log_every == 0:
                hooks.on_update_end(
                    RolloutLog.progress(self.num_timesteps, self.epoch, self.num_timesteps / (time.time() - self.t0))
                )
                self.epoch += 1
                if self.num_timesteps < total_timesteps:
                    hooks.on_rollout_start(self.epoch)
            return True

    import torch

    torch.set_num_threads(1)
    model.learn(total_timesteps=total_timesteps, callback=_Hooks())
    return model
