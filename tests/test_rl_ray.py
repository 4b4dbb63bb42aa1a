"""`--ray ADDRESS`: the same runs spread over a (here: local, one-CPU) Ray instance."""

import json
from dataclasses import replace

import pytest

ray = pytest.importorskip("ray")
pytest.importorskip("highway_env")

from rl_eval.config import preset  # noqa: E402
from rl_eval.experiment import RunSpec, run_experiment  # noqa: E402


@pytest.mark.integration
def test_runs_on_a_local_ray_instance(tmp_path):
    cfg = replace(preset("smoke"), methods=["dyna_ppo"], tasks=["lane_following"], seeds=[4, 5])
    try:
        results = run_experiment(cfg, tmp_path, ray_address="local")
    finally:
        ray.shutdown()
    assert sorted(r["seed"] for r in results) == [4, 5]
    for s in (4, 5):
        res = json.loads((RunSpec("dyna_ppo", "lane_following", s).dir(tmp_path) / "result.json").read_text())
        assert res["env_steps"] == cfg.total_timesteps
