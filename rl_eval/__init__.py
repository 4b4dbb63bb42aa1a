"""nli-coach RL harness: highway-env tasks, PPO / Dyna-PPO / Dyna-PPO+NLI and a simulated coach."""
