"""Independent numpy forward kinematics of the Franka Research 3 from its published DH table.

Written from Franka's DH table only (Craig / modified convention), not from the MJCF, so tests can
check the MuJoCo model against it. Frame i is reached from frame i-1 by

    T_i = RotX(alpha_i) @ TransX(a_i) @ RotZ(theta_i) @ TransZ(d_i),

and the flange is frame 8 = TransZ(0.107) of frame 7. All poses are in the base frame `fr3_link0`.
"""
import numpy as np

DH_A = np.array([0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088])
DH_D = np.array([0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0])
DH_ALPHA = np.array([0.0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2])
FLANGE_D = 0.107

# The gripper is mounted rotated by -pi/4 about the flange z axis (Franka's hand convention, so that
# q7 = pi/4 aligns the fingers with the base y axis); the TCP lies between the pads on the flange z axis.
# Kept here (not imported from robot.py) so the two stay independent.
TCP_OFFSET = np.array([0.0, 0.0, 0.135])
TCP_YAW = -np.pi / 4


def dh_transform(a: float, d: float, alpha: float, theta: float) -> np.ndarray:
    """(4, 4) modified-DH link transform RotX(alpha) TransX(a) RotZ(theta) TransZ(d)."""
    ca, sa = np.cos(alpha), np.sin(alpha)
    ct, st = np.cos(theta), np.sin(theta)
    return np.array([
        [ct, -st, 0.0, a],
        [st * ca, ct * ca, -sa, -d * sa],
        [st * sa, ct * sa, ca, d * ca],
        [0.0, 0.0, 0.0, 1.0],
    ])


def fk_frames(q: np.ndarray) -> np.ndarray:
    """(8, 4, 4) poses of joint frames 1..7 and the flange for joint angles q (7,)."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (7,):
        raise ValueError(f"q must have shape (7,), got {q.shape}")
    frames = []
    pose = np.eye(4)
    for i in range(7):
        pose = pose @ dh_transform(DH_A[i], DH_D[i], DH_ALPHA[i], q[i])
        frames.append(pose)
    frames.append(pose @ dh_transform(0.0, FLANGE_D, 0.0, 0.0))
    return np.stack(frames)


def fk_dh(q: np.ndarray) -> np.ndarray:
    """(4, 4) flange pose in the base frame for joint angles q (7,)."""
    return fk_frames(q)[-1]


def fk_tcp(q: np.ndarray) -> np.ndarray:
    """(4, 4) TCP pose in the base frame (flange @ yaw(-pi/4) @ offset along z) for q (7,)."""
    c, s = np.cos(TCP_YAW), np.sin(TCP_YAW)
    flange_to_tcp = np.array([
        [c, -s, 0.0, TCP_OFFSET[0]],
        [s, c, 0.0, TCP_OFFSET[1]],
        [0.0, 0.0, 1.0, TCP_OFFSET[2]],
        [0.0, 0.0, 0.0, 1.0],
    ])
    return fk_dh(q) @ flange_to_tcp
