"""Two side depth cameras like DROID's exterior Zed 2i cameras, one on each side of the table.

Intrinsics are a Zed 2i at HD720 (1280 x 720, fx = fy = 530 px, principal point at the image centre)
scaled to the requested resolution. The default 96 x 54 (scale 0.075, fx = fy = 39.75 px) keeps ray
casting cheap on a CPU (5184 rays per camera); any 16:9 size (e.g. 160 x 90, 128 x 72) can be requested.

Conventions
-----------
* Camera frame: OpenCV (x right, y down, z forward along the optical axis). `T_base_cam` (4, 4) maps
  camera-frame points into the robot base frame: p_base = R @ p_cam + t.
* Pixels: u = column, v = row, continuous coordinates with pixel (col i, row j) covering
  [i, i + 1) x [j, j + 1), so its centre is (i + 0.5, j + 0.5); `K` has the principal point at
  (W / 2, H / 2). depth = z in the camera frame (not the ray length).
* MuJoCo cameras look along their local -z with y up and x right, so the MuJoCo camera frame is the
  OpenCV frame rotated by pi about x: R_mj = R_cv @ diag(1, -1, -1). MuJoCo's `fovy` is the vertical
  field of view 2 atan(H / (2 fy)) in degrees (MuJoCo assumes square pixels and a centred principal
  point, which holds here).
* Ray directions from `pixel_rays` are in the world frame; the base frame sits at `base_pos` (3,) in the
  world (the scene passes franka_scene.scene.BASE_POS), with no rotation.
"""
from dataclasses import dataclass

import numpy as np

from franka_scene.assets import mat_to_quat

ZED_WIDTH, ZED_HEIGHT = 1280, 720
ZED_FOCAL = 530.0  # px at 1280 x 720
DEFAULT_WIDTH, DEFAULT_HEIGHT = 96, 54
CAMERA_NAMES = ("cam_left", "cam_right")
# eye and look-at target in the base frame: either side of the table, a little in front of the base,
# looking down at the middle of the workspace
CAMERA_EYES = (np.array([0.15, 0.62, 0.48]), np.array([0.15, -0.62, 0.48]))
CAMERA_TARGET = np.array([0.5, 0.0, 0.02])


@dataclass(frozen=True)
class Camera:
    """A pinhole depth camera. K (3, 3); T_base_cam (4, 4) OpenCV camera -> base frame."""
    name: str
    width: int
    height: int
    K: np.ndarray
    T_base_cam: np.ndarray

    @property
    def fovy_deg(self) -> float:
        return float(np.degrees(2.0 * np.arctan(self.height / (2.0 * self.K[1, 1]))))


def zed_intrinsics(width: int, height: int) -> np.ndarray:
    """(3, 3) Zed 2i HD720 intrinsics scaled to width x height (must keep the 16:9 aspect ratio)."""
    if width <= 0 or height <= 0:
        raise ValueError(f"camera width/height must be positive, got {width} x {height}")
    if abs(width / height - ZED_WIDTH / ZED_HEIGHT) > 0.02:
        raise ValueError(f"camera width x height = {width} x {height} must keep the Zed's 16:9 aspect ratio")
    s = width / ZED_WIDTH
    return np.array([[ZED_FOCAL * s, 0.0, width / 2.0], [0.0, ZED_FOCAL * s, height / 2.0], [0.0, 0.0, 1.0]])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) T_base_cam of an OpenCV camera at `eye` (3,) whose optical axis points at `target` (3,)."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to `up`")
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)  # points down in the image
    t = np.eye(4)
    t[:3, :3] = np.stack([x, y, z], axis=1)
    t[:3, 3] = eye
    return t


def make_cameras(width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT) -> tuple:
    """The two side cameras (cam_left at +y, cam_right at -y) at the given resolution."""
    k = zed_intrinsics(width, height)
    return tuple(Camera(name, int(width), int(height), k.copy(), look_at(eye, CAMERA_TARGET))
                 for name, eye in zip(CAMERA_NAMES, CAMERA_EYES))


def intrinsics(cam: Camera) -> np.ndarray:
    """(3, 3) camera matrix K."""
    return cam.K


def extrinsics(cam: Camera) -> np.ndarray:
    """(4, 4) T_base_cam (OpenCV camera frame -> robot base frame)."""
    return cam.T_base_cam


def project(points_base: np.ndarray, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame points (..., 3) -> pixel coordinates uv (..., 2) and depth (...,) (camera z, m).

    Points behind the camera get depth <= 0 and meaningless uv; callers mask with depth > 0.
    """
    p = np.asarray(points_base, float)
    if p.shape[-1] != 3:
        raise ValueError(f"project: points_base must have shape (..., 3), got {p.shape}")
    r, t = cam.T_base_cam[:3, :3], cam.T_base_cam[:3, 3]
    pc = (p - t) @ r  # = R^T (p - t)
    depth = pc[..., 2]
    safe = np.where(np.abs(depth) < 1e-12, 1e-12, depth)
    uv = np.stack([cam.K[0, 0] * pc[..., 0] / safe + cam.K[0, 2],
                   cam.K[1, 1] * pc[..., 1] / safe + cam.K[1, 2]], axis=-1)
    return uv, depth


def backproject(uv: np.ndarray, depth: np.ndarray, cam: Camera) -> np.ndarray:
    """Pixel coordinates uv (..., 2) with depth (...,) (camera z, m) -> base-frame points (..., 3)."""
    uv, depth = np.asarray(uv, float), np.asarray(depth, float)
    if uv.shape[-1] != 2 or uv.shape[:-1] != depth.shape:
        raise ValueError(f"backproject: uv must be (..., 2) and depth (...), got {uv.shape} and {depth.shape}")
    x = (uv[..., 0] - cam.K[0, 2]) / cam.K[0, 0] * depth
    y = (uv[..., 1] - cam.K[1, 2]) / cam.K[1, 1] * depth
    pc = np.stack([x, y, depth], axis=-1)
    return pc @ cam.T_base_cam[:3, :3].T + cam.T_base_cam[:3, 3]


def pixel_uv(cam: Camera) -> np.ndarray:
    """(H * W, 2) pixel-centre coordinates, row-major (index = v * W + u)."""
    u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    return np.stack([u.ravel(), v.ravel()], axis=-1)


def pixel_rays(cam: Camera, base_pos=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-frame ray origins (H * W, 3) and unit directions (H * W, 3) through every pixel centre.

    Row-major pixel order (index = v * W + u). A hit at distance `dist` along a ray has depth
    dist * ray_depth_factor(cam)[index].
    """
    uv = pixel_uv(cam)
    d_cam = np.stack([(uv[:, 0] - cam.K[0, 2]) / cam.K[0, 0], (uv[:, 1] - cam.K[1, 2]) / cam.K[1, 1],
                      np.ones(len(uv))], axis=-1)
    d_cam /= np.linalg.norm(d_cam, axis=-1, keepdims=True)
    dirs = d_cam @ cam.T_base_cam[:3, :3].T
    origins = np.broadcast_to(cam.T_base_cam[:3, 3] + np.asarray(base_pos, float), dirs.shape).copy()
    return origins, dirs


def ray_depth_factor(cam: Camera) -> np.ndarray:
    """(H * W,) camera-z component of each unit pixel ray: depth = ray length * factor."""
    uv = pixel_uv(cam)
    d_cam = np.stack([(uv[:, 0] - cam.K[0, 2]) / cam.K[0, 0], (uv[:, 1] - cam.K[1, 2]) / cam.K[1, 1],
                      np.ones(len(uv))], axis=-1)
    return 1.0 / np.linalg.norm(d_cam, axis=-1)


def mujoco_camera_pose(cam: Camera, base_pos=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """World position (3,) and wxyz quaternion (4,) of the MuJoCo camera (looks along -z, y up)."""
    r_mj = cam.T_base_cam[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    return cam.T_base_cam[:3, 3] + np.asarray(base_pos, float), mat_to_quat(r_mj)


def add_mujoco_cameras(spec, cams, base_pos=(0.0, 0.0, 0.0)) -> None:
    """Add the cameras to an MjSpec's worldbody (named cam.name, fovy and resolution set)."""
    for cam in cams:
        pos, quat = mujoco_camera_pose(cam, base_pos)
        c = spec.worldbody.add_camera(name=cam.name, pos=pos, quat=quat)
        c.fovy = cam.fovy_deg
        c.resolution = [cam.width, cam.height]
