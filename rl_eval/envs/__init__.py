"""Gymnasium ids for the tasks (registered on import; highway-env is imported only by ``gym.make``).

>>> import gymnasium as gym, rl_eval.envs
>>> env = gym.make("nli/FullLap-v0")
"""

from __future__ import annotations

from nli_taxonomy.extras import require_extra

require_extra("rl", what="rl_eval.envs (the highway-env tasks)", modules=("gymnasium", "highway_env"))

import gymnasium as gym  # after the check: without the rl extra, say so (not a ModuleNotFoundError)

ENV_IDS = {
    "lane_following": "nli/LaneFollowing-v0",
    "full_lap": "nli/FullLap-v0",
    "avoidance": "nli/Avoidance-v0",
}


def register_envs() -> None:
    for task, env_id in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="rl_eval.envs.racetrack:RacetrackTaskEnv", kwargs={"task": task})


def make_env(task: str = "full_lap", render_mode: str | None = None, observation: str = "kinematic", **overrides):
    """The task environment (no gymnasium wrappers: the fast path for our own agents).

    ``observation="front_view"`` wraps it in :class:`~rl_eval.envs.front_view.FrontViewObservation`
    (a 160x80 RGB view ahead of the car + speed, for the paper's residual CNN; ~10x slower).
    """
    from rl_eval.envs.racetrack import RacetrackTaskEnv, TaskConfig

    if observation not in ("kinematic", "front_view"):
        raise ValueError(f"make_env: observation must be kinematic or front_view, got {observation!r}")
    if observation == "front_view":
        render_mode = "rgb_array"
    cfg = task if isinstance(task, TaskConfig) else TaskConfig(task=task)
    env = RacetrackTaskEnv(cfg, render_mode=render_mode, **overrides)
    if observation == "front_view":
        from rl_eval.envs.front_view import FrontViewObservation

        return FrontViewObservation(env)
    return env


register_envs()
