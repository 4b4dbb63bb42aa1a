# Fourth tuning pass (beyond the paper) on seeds 0-9; see TUNING.md.
# The bc0.5_mem row (PPOConfig.override_bc_memory = 100_000) needs commit b0c69f9: the option was removed after this pass.
# Run from an empty folder: python tune_bc_pass4_seeds0-9.py baseline paper_start0 bc0.5 bc1.0 bc0.5_start0 bc1.0_start0
import logging, sys, time
from dataclasses import replace
from rl_eval.experiment import preset, run_experiment
logging.basicConfig(level=logging.WARNING)
base = replace(preset("paper"), tasks=["full_lap"], seeds=list(range(10)), lap_eval_episodes=10, save_video=False)
variants = {  # name: (BC weight, coach start epoch); BC weight None = no coach (DynaPPO)
    "baseline": (None, 1),
    "paper_start0": (0.0, 0),
    "bc1.0_start0": (1.0, 0),
    "bc0.5": (0.5, 1),
    "bc1.0": (1.0, 1),
    "bc0.5_start0": (0.5, 0),
}
if __name__ == "__main__":
    for name in sys.argv[1:]:
        bc, start = variants[name]
        cfg = replace(base, name=name, methods=["dyna_ppo" if bc is None else "dyna_ppo_nli_text"],
                      ppo=replace(base.ppo, override_bc_coef=bc or 0.0),
                      coach=replace(base.coach, start_epoch=start))
        t = time.time()
        run_experiment(cfg, f"runs/tune_bc4/{name}", workers=2, progress=False)
        print(name, "done", round(time.time() - t), flush=True)
