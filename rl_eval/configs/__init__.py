"""The packaged ExperimentConfig files: ``<name>.toml`` is ``nli rl compare --config <name>``.

Presets (``smoke``, ``demo``, ``full``, ``paper``, ``reference``) at the top; ``tuning/`` holds the tuning
passes of ``benchmarks/results/rl_compare/TUNING.md``, one file per variant. Keys are the fields of
:class:`rl_eval.experiment.ExperimentConfig`; ``[ppo]``, ``[reward_model]`` and ``[coach]`` tables set the
sub-configs. A key left out keeps the dataclass default.
"""
