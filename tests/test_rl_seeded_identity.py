"""A seeded Dyna-PPO+NLI run gives the same weights and the same words, bit for bit, across refactors.

What a user depends on: the README's figures come from seeded runs, and a change that only moves code (the
coach's schedule into a callback, its vocabulary read from the taxonomy, issue 22) must reproduce them. The
run goes through the harness a user runs (``rl_eval.experiment.run_one``): the real highway-env, the shipped
classifier on the text channel, the coach switched on at epoch 1 and off again after 2 epochs, so the schedule
is crossed both ways.

The digests were recorded from the code before issue 22 (4). A change that is *meant* to change what a
seeded run does (a new coach rule, another classifier, another torch) updates them; the failure message
prints the new values. They are platform-bound like any float32 training run: recorded on x86-64 Linux,
torch 2.13.0 CPU.
"""

from __future__ import annotations

import hashlib
import json

import pytest

from rl_eval.algos.ppo import PPOConfig
from rl_eval.coach import CoachConfig
from rl_eval.commands import InstructionQueue
from rl_eval.config import ExperimentConfig
from rl_eval.experiment import RunSpec, run_one

TRAFFIC_COACH = {"channel": "oracle", "traffic": "anticipate", "pass_lane_change": True}
CASES = {
    # the paper's method on the text channel: the shipped classifier reads every word
    "text": (RunSpec("dyna_ppo_nli_text", "full_lap", 7), {}, {}),
    # traffic: the instructor coach (time to collision, near misses) that passes slower cars
    "traffic": (RunSpec("dyna_ppo_nli_oracle", "avoidance", 3), TRAFFIC_COACH, {}),
    # the same two with the Gaussian policy of every result before issue 23 (the presets that reproduce them pin it)
    "text_gaussian": (RunSpec("dyna_ppo_nli_text", "full_lap", 7), {}, {"action_dist": "gaussian"}),
    "traffic_gaussian": (RunSpec("dyna_ppo_nli_oracle", "avoidance", 3), TRAFFIC_COACH, {"action_dist": "gaussian"}),
}
RECORDED = {
    # the default since issue 23 (1), ppo.action_dist = "tanh_gaussian": recorded when the default changed
    "text": {
        "weights": "c06e97420b194e36e361b3affd1d17529b352be7fef7094160e57678bd25b765",
        "instructions": "6e002ceb411887cafb0b86b355f864adc370dc3c415b0459e6ae759a8da27d32",
    },
    "traffic": {
        "weights": "95e25fae115e17a861d674481b20ca683b361ed19b2771cdc3ecb12f72e529de",
        "instructions": "f5ad8ea365857023dbe894dfa4459b6d8c6fb653b29981ce6d0d45119222a20b",
    },
    "text_gaussian": {
        "weights": "9f51a7ca41d6404041c09f1f4469382cd38a4216998ab7d302324409634c41c8",
        "instructions": "dfc45a34a3458233dcaf14c220e0946c4700dc1663fd3695dcad243ca13b514b",
    },
    "traffic_gaussian": {
        "weights": "f35052e4fb69f12087454b3a729853dc0006dd294c3a4995d3a40a9b55cc76e5",
        "instructions": "be507a66b7f81c3adcd6ff9f71332640d31d29fad003f37b588f70903cbb6d03",
    },
}
"""sha256 of the saved agent's tensors and of the coach's instruction log. ``traffic_gaussian`` keeps the digests
recorded before issue 22 (4), for ``ppo.action_dist = "gaussian"`` (issue 23's faster PPO gives the same bits); the
default cases were re-recorded when the default became ``tanh_gaussian`` (issue 23 (1)); the text cases again with
corpus v4 and the model retrained on it (d8d8221: the coach's test-split sentences and their readings changed), and
once more when the model was retrained on the fused encoder export with the fused AdamW (issue 24: some test-split
sentences are read differently; the traffic cases' coach speaks through the oracle channel, so theirs stand)"""


def _cfg(spec: RunSpec, ppo: dict | None = None, **coach) -> ExperimentConfig:
    """5 rollouts of 96 steps: coach off in epoch 0, on in 1-2, off in 3-4."""
    return ExperimentConfig(
        name="seeded-identity",
        methods=[spec.method],
        tasks=[spec.task],
        seeds=[spec.seed],
        total_timesteps=480,
        eval_episodes=1,
        lap_eval_episodes=1,
        curve_episodes=1,
        save_video=False,
        ppo=PPOConfig(num_steps=96, num_minibatches=4, update_epochs=2, **(ppo or {})),
        coach=CoachConfig(
            **{
                "channel": "text",
                "start_epoch": 1,
                "stop_after_epochs": 2,
                "silence_prob": 0.0,
                "min_gap_s": 1.0,
                **coach,
            }
        ),
    )


def _weights_digest(run_dir) -> str:
    from safetensors.numpy import load_file

    h = hashlib.sha256()
    for name, arr in sorted(load_file(str(run_dir / "agent" / "model.safetensors")).items()):
        h.update(name.encode())
        h.update(str(arr.dtype).encode())
        h.update(arr.tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module", params=sorted(CASES))
def seeded_run(request, tmp_path_factory):
    """The run's folder and every instruction the coach put into the queue, in order."""
    items = []
    put = InstructionQueue.put

    def spy(self, item):
        items.append(item)
        put(self, item)

    mp = pytest.MonkeyPatch()
    mp.setattr(InstructionQueue, "put", spy)
    try:
        spec, coach, ppo = CASES[request.param]
        root = tmp_path_factory.mktemp("seeded")
        result = run_one(spec, _cfg(spec, ppo, **coach), root)
    finally:
        mp.undo()
    said = [
        {
            "subtype": it.instruction.subtype,
            "text": it.instruction.text,
            "source": it.source,
            "confidence": round(float(it.instruction.confidence), 6),
            "applied_step": it.applied_step,
            **{k: it.stamps[k] for k in ("seen_step", "spoken_step")},
        }
        for it in items
    ]
    return request.param, result, spec.dir(root), said


def test_the_schedule_is_crossed_both_ways(seeded_run):
    _, result, run_dir, said = seeded_run
    curve = json.loads((run_dir / "curve.json").read_text())
    assert [p["coach_active"] for p in curve] == [False, True, True, False, False]
    assert said and result["instructions_spoken"] == len(said)
    # the words land while the coach is on (epochs 1-2: env steps 96..287), or just after: its reaction delay
    landed = [s["applied_step"] for s in said if s["applied_step"] is not None]
    assert landed and all(96 <= t < 288 + 10 for t in landed), landed


def test_seeded_run_gives_the_recorded_weights_and_words(seeded_run):
    case, _, run_dir, said = seeded_run
    got = {
        "weights": _weights_digest(run_dir),
        "instructions": hashlib.sha256(json.dumps(said, sort_keys=True).encode()).hexdigest(),
    }
    assert got == RECORDED[case], f"the seeded {case} run changed: {got} (instructions: {said})"
