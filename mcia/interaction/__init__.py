"""The coordinatable interaction space (SPEC §4) and the planner's environment (SPEC §5)."""
