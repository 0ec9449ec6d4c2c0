"""Deployment: a robot-agnostic control loop (capture, track, infer, command) with latency accounting."""
from coil_jax.deploy.latency import STAGES, LatencyTracker
from coil_jax.deploy.loop import EpisodeResult, LoopConfig, fuse_point_cloud, run_episode
from coil_jax.deploy.robot import Robot, RobotObservation

__all__ = ["STAGES", "EpisodeResult", "LatencyTracker", "LoopConfig", "Robot", "RobotObservation",
           "fuse_point_cloud", "run_episode"]
