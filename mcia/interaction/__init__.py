"""The coordinatable interaction space (docs/METHOD.md §4) and the planner's environment (docs/METHOD.md §6)."""
