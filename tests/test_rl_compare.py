"""The smoke comparison end to end: runs, resumability, the paper-shaped table, the notebook."""

import json
import os
from pathlib import Path

import pytest

pytest.importorskip("highway_env")

from rl_eval.config import ExperimentConfig, load_config, preset
from rl_eval.experiment import ConfigMismatch, RunSpec, run_experiment  # noqa: E402
from rl_eval.report import write_report  # noqa: E402


from conftest import nli_cli_app as _nli_app  # noqa: E402  (the app behind the `nli` script)


def _strict_json(text: str):
    """json.loads that refuses NaN / Infinity, as strict parsers do."""

    def bad(c):
        raise ValueError(f"non-standard JSON constant {c}")

    return json.loads(text, parse_constant=bad)


def _cli(args):
    from typer.testing import CliRunner

    app = _nli_app()

    r = CliRunner().invoke(app, args)
    assert r.exception is None or isinstance(r.exception, SystemExit), f"traceback, not a message: {r.exception!r}"
    return r


@pytest.fixture(scope="module")
def smoke_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("rl_smoke")
    run_experiment(preset("smoke"), root, workers=1, progress=False)
    return root


def test_smoke_comparison_writes_every_run_with_config_and_seed(smoke_dir):
    cfg = preset("smoke")
    epochs = cfg.total_timesteps // cfg.ppo.num_steps
    for task in cfg.tasks:
        for m in cfg.methods:
            for s in cfg.seeds:
                d = RunSpec(m, task, s).dir(smoke_dir)
                res = _strict_json((d / "result.json").read_text())
                conf = _strict_json((d / "config.json").read_text())
                assert conf["seed"] == s and conf["method"] == m and res["env_steps"] == cfg.total_timesteps
                assert conf["experiment"] == cfg.to_dict() and conf["trained_with"]["bc"]["coef"] == 0.0
                assert 0 <= res["lap_completion_pct"] <= 100
                assert res["episodes"] == (cfg.eval_episodes if task == "lane_following" else cfg.lap_eval_episodes)
                curve = _strict_json((d / "curve.json").read_text())
                assert len(curve) >= 1
                # one learning-curve point per epoch, at the end of each rollout
                assert [p["global_step"] for p in curve] == [
                    cfg.ppo.num_steps * (i + 1) for i in range(epochs // cfg.curve_every_epochs)
                ]
                assert (d / "agent" / "model.safetensors").stat().st_size > 1000 and (
                    d / "agent" / "config.json"
                ).is_file()
                if m == "dyna_ppo_nli_oracle":  # coached from epoch 1 (coach.start_epoch): it spoke and overrode
                    assert res["instructions_spoken"] > 0 and 0 < res["overridden_share"] < 1
                    assert [p["coach_active"] for p in curve] == [e >= cfg.coach.start_epoch for e in range(epochs)]
                    assert (d / "override_log.parquet").is_file() and res["beta"] is not None
                else:  # the uncoached baseline hears nothing
                    assert res["instructions_spoken"] == 0 and res["overridden_share"] == 0
                    assert not any(p["coach_active"] for p in curve) and not (d / "override_log.parquet").exists()
    exp = _strict_json((smoke_dir / "experiment.json").read_text())
    assert exp == cfg.to_dict()
    import pyarrow.parquet as pq

    res = json.loads((RunSpec("dyna_ppo_nli_oracle", "full_lap", 1).dir(smoke_dir) / "result.json").read_text())
    rows = pq.read_table(
        RunSpec("dyna_ppo_nli_oracle", "full_lap", 1).dir(smoke_dir) / "override_log.parquet"
    ).to_pylist()
    assert len(rows) == round(res["overridden_share"] * res["env_steps"]) > 0  # every overridden transition is logged
    steer = {"turn_left": -0.3, "turn_right": 0.3, "go_straight": 0.0}
    for r in rows:
        if r["subtype"] in steer:
            assert r["action"][0] == pytest.approx(steer[r["subtype"]]) and r["env_action"][0] == pytest.approx(
                steer[r["subtype"]]
            )


def test_smoke_report_has_the_paper_table(smoke_dir):
    md = write_report(smoke_dir).read_text()
    assert "| | Success rate | Lap complete % | Cum. Rw | Avg Dev. (m)" in md
    assert "| DynaPPO |" in md and "| DynaPPO+NLI (oracle) |" in md
    assert (smoke_dir / "curve_full_lap.png").stat().st_size > 1000
    cfg = preset("smoke")
    table = md[md.index("**Table 2") : md.index("## Targets")]
    rows = {
        line.split(" | ")[0].lstrip("| "): line.strip("| ").split(" | ")
        for line in table.splitlines()
        if line.startswith("| DynaPPO")
    }
    assert set(rows) == {"DynaPPO", "DynaPPO+NLI (oracle)"}
    for label, cells in rows.items():  # every method has both tasks: lane-following success and the lap columns
        assert "–" not in cells[1:7], (label, cells)
        assert cells[-1] == str(len(cfg.seeds))
    summary = json.loads((smoke_dir / "summary.json").read_text())
    assert {t: set(ms) for t, ms in summary.items()} == {t: set(cfg.methods) for t in cfg.tasks}
    for t in cfg.tasks:
        for m in cfg.methods:
            assert summary[t][m]["seeds"] == cfg.seeds and summary[t][m]["lap_completion_pct"]["n"] == len(cfg.seeds)


def test_rerun_skips_finished_runs(smoke_dir, monkeypatch):
    import rl_eval.algos.ppo as ppo

    d = RunSpec("dyna_ppo", "full_lap", 1).dir(smoke_dir)
    before = (d / "result.json").stat().st_mtime_ns
    write_report(smoke_dir)
    summary = (smoke_dir / "summary.json").read_text()
    trained = []
    monkeypatch.setattr(ppo, "train", lambda *a, **k: trained.append(1))
    results = run_experiment(preset("smoke"), smoke_dir, workers=1, progress=False)
    assert (d / "result.json").stat().st_mtime_ns == before
    assert trained == [] and len(results) == 8 and not any("error" in r for r in results)
    write_report(smoke_dir)
    assert (smoke_dir / "summary.json").read_text() == summary


def test_rerun_with_a_changed_config_is_refused(smoke_dir, monkeypatch):
    """Another budget or coach in the same folder would mix old and new runs in one report: refused."""
    from dataclasses import replace

    import rl_eval.algos.ppo as ppo

    trained = []
    monkeypatch.setattr(ppo, "train", lambda *a, **k: trained.append(1))
    snapshot = {p: p.stat().st_mtime_ns for p in smoke_dir.rglob("*.json")}
    with pytest.raises(ConfigMismatch) as e:
        run_experiment(replace(preset("smoke"), total_timesteps=256), smoke_dir, workers=1, progress=False)
    msg = str(e.value)
    assert "total_timesteps: 512 -> 256" in msg and str(RunSpec("dyna_ppo", "full_lap", 1).dir(smoke_dir)) in msg
    assert "--overwrite" in msg and "new --out" in msg
    smoke = preset("smoke")
    with pytest.raises(ConfigMismatch, match="coach.min_gap_s: 2.0 -> 9.0"):
        run_experiment(replace(smoke, coach=replace(smoke.coach, min_gap_s=9.0)), smoke_dir, workers=1, progress=False)
    assert trained == [] and {p: p.stat().st_mtime_ns for p in smoke_dir.rglob("*.json")} == snapshot


def test_a_run_made_before_a_setting_existed_is_reused(smoke_dir, monkeypatch, tmp_path):
    """A setting added later (test_policy, coach.pass_lane_change) defaults to the old behaviour: old runs stay valid."""
    import shutil

    import rl_eval.algos.ppo as ppo

    root = tmp_path / "old"
    shutil.copytree(smoke_dir, root)
    for p in [root / "experiment.json", *root.glob("*/*/seed*/config.json")]:
        d = json.loads(p.read_text())
        exp = d.get("experiment", d)
        exp.pop("test_policy")
        exp["coach"].pop("pass_lane_change")
        p.write_text(json.dumps(d))
    trained = []
    monkeypatch.setattr(ppo, "train", lambda *a, **k: trained.append(1))
    run_experiment(preset("smoke"), root, workers=1, progress=False)
    assert trained == []


def test_a_run_folder_written_before_the_bc_table_is_reused(smoke_dir, monkeypatch, tmp_path):
    """Issue 22 (3): PPOConfig's flat BC fields (ppo.override_bc_coef, ppo.bc_components, ...) became the ppo.bc
    table; a folder whose experiment.json and config.json files have the flat keys resumes (the stored side is
    migrated before it is compared), and a flat key that differs from today's setting is still a mismatch."""
    import shutil

    import rl_eval.algos.ppo as ppo
    from rl_eval.algos.ppo import OLD_BC_KEYS

    root = tmp_path / "old"
    shutil.copytree(smoke_dir, root)
    files = [root / "experiment.json", *root.glob("*/*/seed*/config.json")]
    for p in files:
        d = json.loads(p.read_text())
        exp = d.get("experiment", d)
        bc = exp["ppo"].pop("bc")
        exp["ppo"].update({old: bc[new] for old, new in OLD_BC_KEYS.items()})  # as the code before wrote it
        p.write_text(json.dumps(d))
    assert '"override_bc_coef": 0.0' in (root / "full_lap" / "dyna_ppo" / "seed1" / "config.json").read_text()
    trained = []
    monkeypatch.setattr(ppo, "train", lambda *a, **k: trained.append(1))
    results = run_experiment(preset("smoke"), root, workers=1, progress=False)
    assert trained == [] and len(results) == 8 and not any("error" in r for r in results)
    run = root / "full_lap" / "dyna_ppo" / "seed1" / "config.json"
    d = json.loads(run.read_text())
    d["experiment"]["ppo"]["bc_temperature"] = 2.0
    run.write_text(json.dumps(d))
    with pytest.raises(ConfigMismatch, match=r"experiment\.ppo\.bc\.temperature: 2\.0 -> 1\.0"):
        run_experiment(preset("smoke"), root, workers=1, progress=False)
    assert trained == []


def test_sampled_test_policy_drives_the_agent_as_it_trained(tmp_path):
    from dataclasses import replace

    cfg = replace(preset("smoke"), methods=["dyna_ppo"], tasks=["full_lap"], seeds=[1], test_policy="sampled")
    (r,) = run_experiment(cfg, tmp_path, workers=1, progress=False)
    assert r["test_policy"] == "sampled"
    det = run_experiment(replace(cfg, test_policy="deterministic"), tmp_path / "det", workers=1, progress=False)[0]
    assert det["test_policy"] == "deterministic" and det["lap_completion_pct"] != r["lap_completion_pct"]
    assert "sampled actions (test_policy = sampled)" in write_report(tmp_path).read_text()
    mean = run_experiment(replace(cfg, test_policy="mean"), tmp_path / "mean", workers=1, progress=False)[0]
    assert mean["test_policy"] == "mean"
    assert "mean of the policy's sampled actions (test_policy = mean)" in write_report(tmp_path / "mean").read_text()
    with pytest.raises(ValueError, match="test_policy: expected one of deterministic, sampled, mean"):
        replace(cfg, test_policy="median")
    with pytest.raises(ValueError, match=r"needs our agents' Gaussian policy; \['sb3_ppo'\]"):
        replace(cfg, methods=["sb3_ppo"])  # refused before anything trains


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

    app = _nli_app()

    r = CliRunner().invoke(
        app,
        ["rl", "compare", "--config", "smoke", "--out", str(tmp_path), "--seed", "3", "--workers", "1", "--no-videos"],
    )
    assert r.exit_code == 0, r.output
    assert (tmp_path / "REPORT.md").is_file()
    summary = _strict_json((tmp_path / "summary.json").read_text())  # no NaN: null (channel accuracy of uncoached runs)
    assert summary["lane_following"]["dyna_ppo"]["channel_accuracy"]["mean"] is None
    _strict_json((tmp_path / "steps_to_match.json").read_text())
    run = RunSpec("dyna_ppo", "lane_following", 3).dir(tmp_path)
    r = CliRunner().invoke(app, ["rl", "eval", str(run), "--episodes", "2"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["episodes"] == 2 and json.loads(r.output)["policy"] == "deterministic"
    r = CliRunner().invoke(app, ["rl", "eval", str(run), "--episodes", "2", "--sampled"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["policy"] == "sampled"
    r = CliRunner().invoke(app, ["rl", "eval", str(run), "--episodes", "2", "--mean"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["policy"] == "mean"
    r = CliRunner().invoke(app, ["rl", "eval", str(run), "--sampled", "--mean"])
    assert r.exit_code != 0 and "give one" in r.output
    r = CliRunner().invoke(app, ["rl", "eval", str(tmp_path / "nope")])
    assert r.exit_code != 0 and "not a run folder" in r.output


def test_missing_classifier_fails_clearly_or_falls_back_loudly(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    import rl_eval.commands

    app = _nli_app()

    def no_model(model=None, *, taxonomy=None, profile=None, num_threads=1):
        raise RuntimeError("model directory not found")

    monkeypatch.setattr(rl_eval.commands, "load_interpreter", no_model)
    args = [
        "rl",
        "compare",
        "--config",
        "smoke",
        "--methods",
        "dyna_ppo_nli_text",
        "--tasks",
        "lane_following",
        "--seed",
        "1",
        "--steps",
        "256",
        "--workers",
        "1",
        "--no-videos",
    ]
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

    cfg = replace(
        preset("smoke"),
        methods=["dyna_ppo_nli_oracle"],
        tasks=["lane_following"],
        seeds=[1],
        coach=CoachConfig(channel="oracle", start_epoch=0),
    )
    summary = run_robustness(
        cfg, tmp_path, task="lane_following", sweep={"clean": {}, "drop1": {"drop_prob": 1.0}}, workers=1
    )
    assert set(summary) == {"no coach (DynaPPO)", "clean", "drop1"}
    dropped = json.loads(
        RunSpec("dyna_ppo_nli_oracle", "lane_following", 1).dir(tmp_path / "drop1").joinpath("result.json").read_text()
    )
    clean = json.loads(
        RunSpec("dyna_ppo_nli_oracle", "lane_following", 1).dir(tmp_path / "clean").joinpath("result.json").read_text()
    )
    assert dropped["instructions_spoken"] == 0 and clean["instructions_spoken"] > 0
    assert "| drop1 |" in robustness_table(summary)


def test_steps_to_match_counts_seeds_that_never_reach_the_target():
    """Half-the-steps criterion from mean curves; never-reaching seeds count as > budget, not dropped."""
    from rl_eval.report import steps_to_match

    def run(m, seed, ys):
        return {
            "task": "full_lap",
            "method": m,
            "seed": seed,
            "curve": [{"global_step": 1024 * (i + 1), "lap_completion_pct": y} for i, y in enumerate(ys)],
        }

    results = [
        run("dyna_ppo", 1, [10, 10, 20, 60]),
        run("dyna_ppo", 2, [10, 10, 10, 20]),  # level = 40 at 4096
        run("dyna_ppo_nli_text", 1, [10, 100, 100, 100]),
        run("dyna_ppo_nli_text", 2, [10, 10, 10, 10]),
    ]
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

    app = _nli_app()
    from rl_eval.methods import get_method

    def parse_method(name):
        return get_method(name).family, get_method(name).channel

    assert parse_method("dyna_ppo_nli_bc_voice") == ("dyna_ppo_nli_bc", "voice")
    assert parse_method("dyna_ppo_nli_text") == ("dyna_ppo_nli", "text")
    seen, orig = {}, ppo.train

    def spy(env, cfg, **kw):
        seen[cfg.bc.coef] = True
        return orig(env, cfg, **kw)

    monkeypatch.setattr(ppo, "train", spy)
    r = CliRunner().invoke(
        app,
        [
            "rl",
            "compare",
            "--config",
            "smoke",
            "--methods",
            "dyna_ppo_nli_bc_text,dyna_ppo_nli_text",
            "--channel",
            "oracle",
            "--tasks",
            "lane_following",
            "--seed",
            "1",
            "--steps",
            "256",
            "--workers",
            "1",
            "--no-videos",
            "--out",
            str(tmp_path),
        ],
    )
    assert r.exit_code == 0, r.output
    run = RunSpec("dyna_ppo_nli_bc_oracle", "lane_following", 1).dir(tmp_path)
    assert json.loads((run / "config.json").read_text())["experiment"]["override_bc_coef"] == 0.5
    assert seen == {0.5: True, 0.0: True}
    assert json.loads((run / "config.json").read_text())["trained_with"]["bc"]["coef"] == 0.5
    paper_run = RunSpec("dyna_ppo_nli_oracle", "lane_following", 1).dir(tmp_path)
    assert json.loads((paper_run / "config.json").read_text())["trained_with"]["bc"]["coef"] == 0.0
    assert "DynaPPO+NLI+BC (oracle)" in (tmp_path / "REPORT.md").read_text()


def test_gain_summary_reports_the_targets_for_the_paper_method_and_the_bc_extension():
    from rl_eval.report import gain_summary

    def lap(mean, half):
        return {"lap_completion_pct": {"mean": mean, "lo": mean - half, "hi": mean + half, "n": 20}}

    agg = {
        "full_lap": {
            "dyna_ppo": lap(40.0, 15.0),
            "dyna_ppo_nli_text": lap(44.0, 15.0),
            "dyna_ppo_nli_voice": lap(41.0, 15.0),
            "dyna_ppo_nli_bc_text": lap(90.0, 8.0),
            "dyna_ppo_nli_bc_voice": lap(85.0, 9.0),
        }
    }
    lines = "\n".join(gain_summary(agg))
    assert "DynaPPO+NLI+BC (text) / DynaPPO lap completion = 2.25x (90.0% vs 40.0%); 95% CIs do not overlap" in lines
    assert "DynaPPO+NLI (text) / DynaPPO lap completion = 1.10x" in lines and "CIs overlap" in lines
    assert "DynaPPO+NLI+BC: voice keeps 90% of the text channel's gain (+45.0 vs +50.0 points)" in lines
    assert "DynaPPO+NLI: the text channel's gain (+4.0 points; voice +1.0) is within the seeds' noise" in lines


# ------------------------------------------------------------------------------------------------
# The bugs (each test failed on the code before the fix)
# ------------------------------------------------------------------------------------------------
def test_bc_weight_in_the_ppo_settings_is_refused_pointing_at_the_method_weight(tmp_path, monkeypatch):
    """A run labelled as the paper's method must not train with the BC term (PPOConfig.bc.coef; an older file's
    ppo.override_bc_coef): the weight comes only from the method (dyna_ppo_nli_bc_*: ExperimentConfig.override_bc_coef;
    others 0)."""
    from dataclasses import replace

    p = tmp_path / "bc.json"
    p.write_text(json.dumps({"methods": ["dyna_ppo_nli_text"], "ppo": {"override_bc_coef": 0.5}}))
    with pytest.raises(ValueError, match=r"ExperimentConfig\.override_bc_coef"):
        load_config(str(p))
    t = tmp_path / "bc.toml"
    t.write_text('methods = ["dyna_ppo_nli_text"]\n[ppo]\noverride_bc_coef = 0.5\n')
    with pytest.raises(ValueError, match=r"ExperimentConfig\.override_bc_coef"):
        load_config(str(t))
    t.write_text('methods = ["dyna_ppo_nli_text"]\n[ppo.bc]\ncoef = 0.5\n')  # today's form: refused the same
    with pytest.raises(ValueError, match=r"ppo\.bc\.coef = 0\.5 .* ExperimentConfig\.override_bc_coef"):
        load_config(str(t))
    smoke = preset("smoke")
    with pytest.raises(ValueError, match=r"ExperimentConfig\.override_bc_coef"):
        replace(smoke, ppo=replace(smoke.ppo, bc=replace(smoke.ppo.bc, coef=0.5)))
    r = _cli(["rl", "compare", "--config", str(p), "--out", str(tmp_path / "out"), "--workers", "1"])
    assert r.exit_code == 2 and "ExperimentConfig.override_bc_coef" in r.output, r.output
    assert not (tmp_path / "out" / "full_lap").exists()


def test_bc_weight_follows_the_method_whatever_the_experiment_weight(tmp_path, monkeypatch):
    from dataclasses import replace

    import rl_eval.algos.ppo as ppo
    from rl_eval.experiment import run_one

    seen, orig = {}, ppo.train

    def spy(env, cfg, **kw):
        seen[cfg.bc.coef] = seen.get(cfg.bc.coef, 0) + 1
        return orig(env, cfg, **kw)

    monkeypatch.setattr(ppo, "train", spy)
    cfg = replace(
        preset("smoke"),
        tasks=["lane_following"],
        seeds=[1],
        total_timesteps=256,
        override_bc_coef=0.7,
        methods=["dyna_ppo", "dyna_ppo_nli_oracle", "dyna_ppo_nli_bc_oracle"],
    )
    for m in cfg.methods:
        run_one(RunSpec(m, "lane_following", 1), cfg, tmp_path)
    assert seen == {0.0: 2, 0.7: 1}


def test_rerun_into_the_same_folder_with_another_budget_is_refused(tmp_path):
    args = [
        "rl",
        "compare",
        "--config",
        "smoke",
        "--methods",
        "dyna_ppo",
        "--tasks",
        "lane_following",
        "--seed",
        "1",
        "--workers",
        "1",
        "--no-videos",
        "--out",
        str(tmp_path),
    ]
    r = _cli(args + ["--steps", "256"])
    assert r.exit_code == 0, r.output
    res = RunSpec("dyna_ppo", "lane_following", 1).dir(tmp_path) / "result.json"
    before = res.read_text()
    r = _cli(args + ["--steps", "512"])
    assert r.exit_code != 0, r.output  # the old code reused the 256-step run in a "512-step" report
    assert "total_timesteps" in r.output and "seed1" in r.output and "--overwrite" in r.output
    assert res.read_text() == before
    # --overwrite redoes it with the new budget
    r = _cli(args + ["--steps", "512", "--overwrite"])
    assert r.exit_code == 0, r.output
    assert json.loads(res.read_text())["env_steps"] == 512
    # adding a method and a seed with the same settings is fine; experiment.json then lists them all
    r = _cli(
        args[:5]
        + [
            "ppo",
            "--tasks",
            "lane_following",
            "--seeds",
            "1,2",
            "--workers",
            "1",
            "--no-videos",
            "--out",
            str(tmp_path),
            "--steps",
            "512",
        ]
    )
    assert r.exit_code == 0, r.output
    exp = json.loads((tmp_path / "experiment.json").read_text())
    assert exp["methods"] == ["ppo", "dyna_ppo"] and exp["seeds"] == [1, 2] and exp["total_timesteps"] == 512
    assert "| PPO |" in (tmp_path / "REPORT.md").read_text() and "| DynaPPO |" in (tmp_path / "REPORT.md").read_text()
    # a folder whose experiment.json is another experiment is refused too, even before any run differs
    exp["ppo"]["learning_rate"] = 0.1
    (tmp_path / "experiment.json").write_text(json.dumps(exp))
    r = _cli(args + ["--steps", "512"])
    assert r.exit_code != 0 and "experiment.json" in r.output and "ppo.learning_rate" in r.output, r.output


@pytest.mark.parametrize(
    "args, message",
    [
        (["--steps", "-5"], "--steps"),
        (["--steps", "0"], "--steps"),
        (["--steps", "300"], "total_timesteps (--steps) must be a multiple of ppo.num_steps (256), got 300"),
        (["--seeds", "1,1"], "given twice"),
        (["--seeds", "1,x"], "--seeds: expected comma-separated integers"),
        (["--eval-episodes", "0"], "--eval-episodes"),
        (["--methods", "dqn"], "unknown method 'dqn'; known: ppo, dyna_ppo,"),
        (["--tasks", "full_lap,full_lap"], "listed twice: full_lap"),
    ],
)
def test_cli_refuses_bad_options_with_a_message(tmp_path, args, message):
    r = _cli(["rl", "compare", "--config", "smoke", "--out", str(tmp_path), "--workers", "1"] + args)
    assert r.exit_code == 2 and message in r.output, r.output
    assert "Traceback" not in r.output and not (tmp_path / "experiment.json").exists()


@pytest.mark.parametrize(
    "suffix, text",
    [
        (".json", '{"total_timesteps": "8192"}'),
        (".toml", 'total_timesteps = "8192"\n'),
    ],
)
def test_a_wrongly_typed_config_value_is_one_message_naming_key_and_type(tmp_path, suffix, text):
    p = tmp_path / f"bad{suffix}"
    p.write_text(text)
    with pytest.raises(ValueError, match=r"total_timesteps: expected int, got str '8192'"):
        load_config(str(p))
    r = _cli(["rl", "compare", "--config", str(p), "--out", str(tmp_path / "out")])
    assert r.exit_code == 2 and "total_timesteps: expected int, got str" in r.output, r.output
    assert r.output.count("error:") == 1 and "Traceback" not in r.output


def _compare_cmd(tmp_path, task: str, seeds: int, steps: int, ppo: str) -> list[str]:
    """`nli rl compare --workers 2` of dyna_ppo on ``task``, seeds 1..``seeds``, one test episode (a subprocess's argv)."""
    import sys

    cfg = tmp_path / "cfg.toml"
    cfg.write_text(
        f'name = "sub"\nmethods = ["dyna_ppo"]\ntasks = ["{task}"]\nseeds = {list(range(1, seeds + 1))}\n'
        f"total_timesteps = {steps}\neval_episodes = 1\nlap_eval_episodes = 1\ncurve_episodes = 1\n"
        f"save_video = false\n[ppo]\n{ppo}\n"
    )
    return [
        sys.executable,
        "-m",
        "nli_coach.cli",
        "rl",
        "compare",
        "--config",
        str(cfg),
        "--out",
        str(tmp_path / "out"),
        "--workers",
        "2",
    ]


def test_compare_workers_die_with_a_killed_parent(tmp_path):
    """kill -9 of `nli rl compare` must not leave workers training into the folder a rerun will use."""
    import signal
    import subprocess
    import time

    from conftest import child_pids, pid_alive, reap, wait_for

    cmd = _compare_cmd(tmp_path, "full_lap", seeds=4, steps=20480, ppo="num_steps = 1024")
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    workers: list[int] = []
    try:

        def training() -> bool:  # two workers have started a run (each writes its config.json first)
            return len(list((tmp_path / "out").glob("full_lap/dyna_ppo/seed*/config.json"))) >= 2

        wait_for(lambda: training() or proc.poll() is not None, 120, "two runs to start")
        assert proc.poll() is None, proc.stderr.read()
        workers = child_pids(proc.pid)
        assert len(workers) >= 2, workers
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        t0 = time.monotonic()
        wait_for(lambda: not any(pid_alive(w) for w in workers), 5, f"workers {workers} to die with their parent")
        assert time.monotonic() - t0 < 5
    finally:
        reap(proc, workers)
    assert not list((tmp_path / "out").glob("full_lap/dyna_ppo/seed*/result.json"))


def test_compare_with_two_workers_finishes_more_runs_than_workers(tmp_path):
    """Pool workers are replaced after each run (maxtasksperchild=1); ending the pool must not hang on a lost lock."""
    import subprocess

    cmd = _compare_cmd(
        tmp_path, "lane_following", seeds=5, steps=256, ppo="num_steps = 256\nnum_minibatches = 4\nupdate_epochs = 1"
    )
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    assert len(list((tmp_path / "out").glob("lane_following/dyna_ppo/seed*/result.json"))) == 5
    assert (tmp_path / "out" / "REPORT.md").is_file()


def test_a_text_coached_run_made_with_another_classifier_is_not_resumed(tmp_path, monkeypatch):
    """The text coach's readings come from the classifier: a run made with another one (a retrained default
    model) is refused, naming the classifier, while the uncoached baseline in the same folder stays valid."""
    from dataclasses import replace

    import rl_eval.algos.ppo as ppo
    from rl_eval.experiment import classifier_fingerprint

    cfg = replace(preset("smoke"), methods=["dyna_ppo", "dyna_ppo_nli_text"], tasks=["lane_following"], seeds=[1])
    run_experiment(cfg, tmp_path, workers=1, progress=False)
    text_run = RunSpec("dyna_ppo_nli_text", "lane_following", 1).dir(tmp_path)
    stored = json.loads((text_run / "config.json").read_text())
    assert stored["classifier"] == classifier_fingerprint() and len(stored["classifier"]) == 16
    baseline = json.loads((RunSpec("dyna_ppo", "lane_following", 1).dir(tmp_path) / "config.json").read_text())
    assert baseline["classifier"] is None
    stored["classifier"] = "0" * 16  # as if made by another model
    (text_run / "config.json").write_text(json.dumps(stored))
    trained = []
    monkeypatch.setattr(ppo, "train", lambda *a, **k: trained.append(1))
    with pytest.raises(ConfigMismatch) as e:
        run_experiment(cfg, tmp_path, workers=1, progress=False)
    msg = str(e.value)
    assert f'classifier: "{"0" * 16}" -> "{classifier_fingerprint()}"' in msg and str(text_run) in msg
    assert "dyna_ppo/seed1" not in msg.replace("dyna_ppo_nli_text/seed1", "")
    assert trained == []
