import json, logging, sys, time
from dataclasses import replace
from rl_eval.experiment import preset, run_experiment
from rl_eval.coach import CoachConfig
logging.basicConfig(level=logging.WARNING)
base = preset("full")
base = replace(base, tasks=["full_lap"], seeds=[0,1,2,3,4], lap_eval_episodes=10, save_video=False)
variants = {
  "baseline": (["dyna_ppo"], base.coach),
  "coach_current": (["dyna_ppo_nli_text"], CoachConfig(start_epoch=1, steer_duration_s=0.5)),
  "coach_sparse_stop6": (["dyna_ppo_nli_text"], CoachConfig(start_epoch=1, steer_duration_s=0.5, min_gap_s=4.0, praise_every_s=6.0, stop_after_epochs=6)),
  "coach_sparse": (["dyna_ppo_nli_text"], CoachConfig(start_epoch=1, steer_duration_s=0.5, min_gap_s=4.0, praise_every_s=6.0)),
  "coach_td1_sparse_stop6": (["dyna_ppo_nli_text"], CoachConfig(start_epoch=1, min_gap_s=4.0, praise_every_s=6.0, stop_after_epochs=6)),
  "coach_actions_stop6": (["dyna_ppo_nli_text"], CoachConfig(start_epoch=1, steer_duration_s=0.5, kinds="actions", min_gap_s=3.0, stop_after_epochs=6)),
  "coach_sparse6": (["dyna_ppo_nli_text"], CoachConfig(start_epoch=1, steer_duration_s=0.5, min_gap_s=6.0, praise_every_s=6.0)),
  "coach_sparse_td1": (["dyna_ppo_nli_text"], CoachConfig(start_epoch=1, min_gap_s=4.0, praise_every_s=6.0)),
  "coach_sparse_start3": (["dyna_ppo_nli_text"], CoachConfig(start_epoch=3, steer_duration_s=0.5, min_gap_s=4.0, praise_every_s=6.0)),
}
for name in (sys.argv[1:] if __name__ == "__main__" else []):
    m, c = variants[name]
    t = time.time()
    run_experiment(replace(base, name=name, methods=m, coach=c), name, workers=2, progress=False)
    print(name, "done", round(time.time()-t), flush=True)
