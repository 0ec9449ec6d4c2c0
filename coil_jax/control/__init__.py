"""Batched end-effector control: damped-least-squares differential IK on the MJX model.

Maps the 10-D action (TCP position, 6D rotation, gripper command; robot base frame) to the 8
position-actuator targets. See `coil_jax.control.ik`.
"""
from coil_jax.control.ik import (
    Controller,
    IKConfig,
    KinematicModel,
    action_to_pose,
    controller_config,
    controller_ctrl,
    ik_step,
    matrix_to_rot6d,
    prepare,
    quat_to_matrix,
    rot6d_to_matrix,
    rotation_error,
    solve_ik,
    tcp_pose,
    tcp_pose_and_jacobian,
)

__all__ = [
    "Controller", "IKConfig", "KinematicModel", "action_to_pose", "controller_config", "controller_ctrl",
    "ik_step", "matrix_to_rot6d", "prepare", "quat_to_matrix", "rot6d_to_matrix", "rotation_error",
    "solve_ik", "tcp_pose", "tcp_pose_and_jacobian",
]
