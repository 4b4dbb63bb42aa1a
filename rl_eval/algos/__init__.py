"""Agents: PPO (cleanrl-style), Dyna-PPO (PPO + a learned reward model), and their NLI variant."""
