"""The packaged ExperimentConfig files: ``<name>.toml`` is ``nli rl compare --config <name>``.

Presets (``smoke``, ``demo``, ``full``, ``paper``, ``reference``, ...) only: the tuning passes of
``benchmarks/results/rl_compare/TUNING.md`` are data, ``benchmarks/data/rl_tuning/<pass>/<variant>.toml``, run by
path. Keys are the fields of
:class:`rl_eval.experiment.ExperimentConfig`; ``[ppo]`` (with ``[ppo.bc]``, the BC term's settings),
``[reward_model]`` and ``[coach]`` tables set the sub-configs. A key left out keeps the dataclass default.
"""
