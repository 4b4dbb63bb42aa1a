"""The smoke comparison end to end: runs, resumability, the paper-shaped table, the notebook."""

import json
import os
from pathlib import Path

import pytest

pytest.importorskip("highway_env")

from rl_eval.experiment import ExperimentConfig, RunSpec, load_config, preset, run_experiment  # noqa: E402
from rl_eval.report import write_report  # noqa: E402


@pytest.fixture(scope="module")
def smoke_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("rl_smoke")
    run_experiment(preset("smoke"), root, workers=1, progress=False)
    return root


def test_smoke_comparison_writes_every_run_with_config_and_seed(smoke_dir):
    cfg = preset("smoke")
    for task in cfg.tasks:
        for m in cfg.methods:
            for s in cfg.seeds:
                d = RunSpec(m, task, s).dir(smoke_dir)
                res = json.loads((d / "result.json").read_text())
                conf = json.loads((d / "config.json").read_text())
                assert conf["seed"] == s and conf["method"] == m and res["env_steps"] == cfg.total_timesteps
                assert 0 <= res["lap_completion_pct"] <= 100
                assert len(json.loads((d / "curve.json").read_text())) >= 1
    import pyarrow.parquet as pq

    res = json.loads((RunSpec("dyna_ppo_nli_oracle", "full_lap", 1).dir(smoke_dir) / "result.json").read_text())
    rows = pq.read_table(RunSpec("dyna_ppo_nli_oracle", "full_lap", 1).dir(smoke_dir) / "override_log.parquet").to_pylist()
    assert len(rows) == round(res["overridden_share"] * res["env_steps"]) > 0  # every overridden transition is logged
    steer = {"turn_left": -0.3, "turn_right": 0.3, "go_straight": 0.0}
    for r in rows:
        if r["subtype"] in steer:
            assert r["action"][0] == pytest.approx(steer[r["subtype"]]) and r["env_action"][0] == pytest.approx(steer[r["subtype"]])


def test_smoke_report_has_the_paper_table(smoke_dir):
    md = write_report(smoke_dir).read_text()
    assert "| | Success rate | Lap complete % | Cum. Rw | Avg Dev. (m)" in md
    assert "| DynaPPO |" in md and "| DynaPPO+NLI (oracle) |" in md
    assert (smoke_dir / "curve_full_lap.png").stat().st_size > 1000


def test_rerun_skips_finished_runs(smoke_dir):
    d = RunSpec("dyna_ppo", "full_lap", 1).dir(smoke_dir)
    before = (d / "result.json").stat().st_mtime_ns
    run_experiment(preset("smoke"), smoke_dir, workers=1, progress=False)
    assert (d / "result.json").stat().st_mtime_ns == before


def test_notebook_executes_on_the_smoke_comparison(smoke_dir):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(Path(__file__).parents[1] / "notebooks" / "03_rl_comparison.ipynb", as_version=4)
    os.environ["NLI_RL_RUN_DIR"] = str(smoke_dir)
    try:
        nbclient.NotebookClient(nb, timeout=120, kernel_name="python3").execute()
    finally:
        os.environ.pop("NLI_RL_RUN_DIR", None)
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "curve points:" in text


def test_config_file_errors_name_the_key(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps({"methods": ["dyna_ppo"], "learning_rate": 1}))
    with pytest.raises(ValueError, match="unknown key.*learning_rate"):
        load_config(str(p))
    with pytest.raises(ValueError, match="unknown method"):
        ExperimentConfig(methods=["dqn"])


def test_cli_compare_and_eval(tmp_path):
    from typer.testing import CliRunner

    from nli_taxonomy.cli import app

    r = CliRunner().invoke(app, ["rl", "compare", "--config", "smoke", "--out", str(tmp_path), "--seed", "3",
                                 "--workers", "1", "--no-videos"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "REPORT.md").is_file()
    run = RunSpec("dyna_ppo", "lane_following", 3).dir(tmp_path)
    r = CliRunner().invoke(app, ["rl", "eval", str(run), "--episodes", "2"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["episodes"] == 2
    r = CliRunner().invoke(app, ["rl", "eval", str(tmp_path / "nope")])
    assert r.exit_code != 0 and "not a run folder" in r.output


def test_missing_classifier_fails_clearly_or_falls_back_loudly(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    import rl_eval.coach
    from nli_taxonomy.cli import app

    def no_model(taxonomy=None):
        raise RuntimeError("model directory not found")

    monkeypatch.setattr(rl_eval.coach, "load_interpreter", no_model)
    args = ["rl", "compare", "--config", "smoke", "--methods", "dyna_ppo_nli_text", "--tasks", "lane_following",
            "--seed", "1", "--steps", "256", "--workers", "1", "--no-videos"]
    r = CliRunner().invoke(app, args + ["--out", str(tmp_path / "a")])
    assert r.exit_code == 2 and "model directory not found" in r.output and "--if-no-classifier oracle" in r.output
    r = CliRunner().invoke(app, args + ["--out", str(tmp_path / "b"), "--if-no-classifier", "oracle"])
    assert r.exit_code == 0, r.output
    assert "ORACLE fallback" in (tmp_path / "b" / "REPORT.md").read_text()
    assert RunSpec("dyna_ppo_nli_oracle", "lane_following", 1).dir(tmp_path / "b").joinpath("result.json").is_file()


def test_robustness_sweep_runs_each_variant(tmp_path):
    from dataclasses import replace

    from rl_eval.coach import CoachConfig
    from rl_eval.robustness import robustness_table, run_robustness

    cfg = replace(preset("smoke"), methods=["dyna_ppo_nli_oracle"], tasks=["lane_following"], seeds=[1],
                  coach=CoachConfig(channel="oracle", start_epoch=0))
    summary = run_robustness(cfg, tmp_path, task="lane_following", sweep={"clean": {}, "drop1": {"drop_prob": 1.0}}, workers=1)
    assert set(summary) == {"no coach (DynaPPO)", "clean", "drop1"}
    dropped = json.loads(RunSpec("dyna_ppo_nli_oracle", "lane_following", 1).dir(tmp_path / "drop1").joinpath("result.json").read_text())
    clean = json.loads(RunSpec("dyna_ppo_nli_oracle", "lane_following", 1).dir(tmp_path / "clean").joinpath("result.json").read_text())
    assert dropped["instructions_spoken"] == 0 and clean["instructions_spoken"] > 0
    assert "| drop1 |" in robustness_table(summary)


def test_steps_to_match_counts_seeds_that_never_reach_the_target():
    """Half-the-steps criterion from mean curves; never-reaching seeds count as > budget, not dropped."""
    from rl_eval.report import steps_to_match

    def run(m, seed, ys):
        return {"task": "full_lap", "method": m, "seed": seed,
                "curve": [{"global_step": 1024 * (i + 1), "lap_completion_pct": y} for i, y in enumerate(ys)]}

    results = [run("dyna_ppo", 1, [10, 10, 20, 60]), run("dyna_ppo", 2, [10, 10, 10, 20]),  # level = 40 at 4096
               run("dyna_ppo_nli_text", 1, [10, 100, 100, 100]), run("dyna_ppo_nli_text", 2, [10, 10, 10, 10])]
    md, d = steps_to_match(results)
    assert d["budget"] == 4096 and d["level"] == pytest.approx(40.0)
    t = d["methods"]["dyna_ppo_nli_text"]
    assert t["steps_to_level"] == 2048 and t["half_budget_met"] is True  # mean curve 55 >= 40 at 2048 <= 4096 / 2
    assert t["reached"] == 1 and t["median_steps_to_target"] is None  # median of {2048, never} is "never"
    assert d["methods"]["dyna_ppo"]["reached"] == 0 and "| DynaPPO+NLI (text) | 2048 | yes |" in md
    assert steps_to_match([run("dyna_ppo_nli_text", 1, [10])]) == ("", {})


def test_paper_preset_shares_everything_but_the_coach():
    cfg = preset("paper")
    assert cfg.methods == ["dyna_ppo", "dyna_ppo_nli_text", "dyna_ppo_nli_bc_text"]
    assert set(cfg.tasks) == {"full_lap", "lane_following"}
    # confirmed on seeds used neither for tuning (0-9) nor by the earlier preset (100-109, 200-219)
    assert len(cfg.seeds) >= 5 and not set(cfg.seeds) & (set(range(10)) | set(range(100, 110)) | set(range(200, 220)))
    assert cfg.coach.min_gap_s >= 4.0 and cfg.coach.start_epoch == 0


def test_bc_method_keeps_its_name_through_channel_mapping_and_gets_the_bc_weight(tmp_path, monkeypatch):
    """``dyna_ppo_nli_bc_*`` (beyond the paper) trains with ExperimentConfig.override_bc_coef; the paper's method with 0."""
    from typer.testing import CliRunner

    import rl_eval.algos.ppo as ppo
    from nli_taxonomy.cli import app
    from rl_eval.experiment import parse_method

    assert parse_method("dyna_ppo_nli_bc_voice") == ("dyna_ppo_nli_bc", "voice")
    assert parse_method("dyna_ppo_nli_text") == ("dyna_ppo_nli", "text")
    seen, orig = {}, ppo.train

    def spy(env, cfg, **kw):
        seen[cfg.override_bc_coef] = True
        return orig(env, cfg, **kw)

    monkeypatch.setattr(ppo, "train", spy)
    r = CliRunner().invoke(app, ["rl", "compare", "--config", "smoke", "--methods", "dyna_ppo_nli_bc_text,dyna_ppo_nli_text",
                                 "--channel", "oracle", "--tasks", "lane_following", "--seed", "1", "--steps", "256",
                                 "--workers", "1", "--no-videos", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    run = RunSpec("dyna_ppo_nli_bc_oracle", "lane_following", 1).dir(tmp_path)
    assert json.loads((run / "config.json").read_text())["experiment"]["override_bc_coef"] == 0.5
    assert seen == {0.5: True, 0.0: True}
    assert "DynaPPO+NLI+BC (oracle)" in (tmp_path / "REPORT.md").read_text()


def test_gain_summary_reports_the_targets_for_the_paper_method_and_the_bc_extension():
    from rl_eval.report import gain_summary

    def lap(mean, half):
        return {"lap_completion_pct": {"mean": mean, "lo": mean - half, "hi": mean + half, "n": 20}}

    agg = {"full_lap": {"dyna_ppo": lap(40.0, 15.0), "dyna_ppo_nli_text": lap(44.0, 15.0), "dyna_ppo_nli_voice": lap(41.0, 15.0),
                        "dyna_ppo_nli_bc_text": lap(90.0, 8.0), "dyna_ppo_nli_bc_voice": lap(85.0, 9.0)}}
    lines = "\n".join(gain_summary(agg))
    assert "DynaPPO+NLI+BC (text) / DynaPPO lap completion = 2.25x (90.0% vs 40.0%); 95% CIs do not overlap" in lines
    assert "DynaPPO+NLI (text) / DynaPPO lap completion = 1.10x" in lines and "CIs overlap" in lines
    assert "DynaPPO+NLI+BC: voice keeps 90% of the text channel's gain (+45.0 vs +50.0 points)" in lines
    assert "DynaPPO+NLI: the text channel's gain (+4.0 points; voice +1.0) is within the seeds' noise" in lines
