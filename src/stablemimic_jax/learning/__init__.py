"""Learners: the MoE / MLP networks, the PPO and gate losses, the PPO trainer."""
