"""Gymnasium ids for the tasks (registered on import; highway-env is imported only by ``gym.make``).

>>> import gymnasium as gym, rl_eval.envs
>>> env = gym.make("nli/FullLap-v0")
"""

from __future__ import annotations

import gymnasium as gym

ENV_IDS = {
    "lane_following": "nli/LaneFollowing-v0",
    "full_lap": "nli/FullLap-v0",
    "avoidance": "nli/Avoidance-v0",
}


def register_envs() -> None:
    for task, env_id in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="rl_eval.envs.racetrack:RacetrackTaskEnv", kwargs={"task": task})


def make_env(task: str = "full_lap", render_mode: str | None = None, **overrides):
    """The unwrapped task environment (no gymnasium wrappers: the fast path for our own agents)."""
    from rl_eval.envs.racetrack import RacetrackTaskEnv, TaskConfig

    if isinstance(task, TaskConfig):
        return RacetrackTaskEnv(task, render_mode=render_mode, **overrides)
    return RacetrackTaskEnv(TaskConfig(task=task), render_mode=render_mode, **overrides)


register_envs()
