"""The tuning passes of benchmarks/results/rl_compare/TUNING.md as ExperimentConfig files (one per variant)."""
