"""Reference methods: Deep COACH (human evaluative feedback) and stable-baselines3 PPO / SAC."""
