"""The transition planner (SPEC §5): a permutation-aware policy network and PPO."""
