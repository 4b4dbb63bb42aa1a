# Tuning of the BC weight (dyna_ppo_nli_bc, beyond the paper) on seeds 0-9; see TUNING.md.
# Run: python benchmarks/results/rl_compare/tune_bc_seeds0-9.py baseline paper_nli bc0.1 bc0.5
import logging, sys, time
from dataclasses import replace
from rl_eval.experiment import preset, run_experiment
logging.basicConfig(level=logging.WARNING)
base = replace(preset("paper"), tasks=["full_lap"], seeds=list(range(10)), lap_eval_episodes=10, save_video=False)
base = replace(base, coach=replace(base.coach, start_epoch=1))  # the preset then: the coach from the second rollout
variants = {
    "baseline": (["dyna_ppo"], 0.0),
    "paper_nli": (["dyna_ppo_nli_text"], 0.0),
    "bc0.1": (["dyna_ppo_nli_text"], 0.1),
    "bc0.5": (["dyna_ppo_nli_text"], 0.5),
}
if __name__ == "__main__":
    for name in sys.argv[1:]:
        m, bc = variants[name]
        t = time.time()
        run_experiment(replace(base, name=name, methods=m, ppo=replace(base.ppo, override_bc_coef=bc)), f"runs/tune_bc/{name}", workers=2, progress=False)
        print(name, "done", round(time.time() - t), flush=True)
