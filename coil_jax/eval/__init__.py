"""Closed-loop evaluation in MJX: tasks, oracles, spec granularities, simulated tracker, metrics, rollouts,
baselines. Submodules are imported on use (tasks/rollout pull in the simulator)."""
