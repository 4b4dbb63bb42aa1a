"""Issue 15: the second traffic attempt explored on seen seeds (an ablation file; see TUNING.md)."""
