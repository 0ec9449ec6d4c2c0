"""Episode videos: MuJoCo offscreen frames of the recorded scene with the keypoints and their flows drawn in.

One renderer for both kinds of episode:

* dataset episodes (`render_episode`; `python -m experiments.render_episode`): the frame, each keypoint
  as a dot coloured by its slot (filled = visible in some camera, hollow = occluded in every camera), its
  flow over the next `flow_horizon` frames as a polyline, and the action's TCP target as a red cross;
* evaluation episodes (`render_eval_episode`; `python -m experiments.evaluate --videos=...`): the
  specified flow (the spec's targets c, blue polylines with a dot per step and a cross at the goal) and
  the executed flow (the ground-truth keypoints' path so far, orange), plus the tracked keypoints u
  (white rings).

How a frame is made: the env's MuJoCo C model is rebuilt (the slot template,
`franka_scene.scene.build_scene_model` with the dataset's SceneConfig, with the episode's per-env rows
written in: `coil_jax.sim.batch_model.apply_fields_to_mjmodel`), the recorded `qpos` of the frame is set
(`mj_kinematics` + `mj_camlight`) and `mujoco.Renderer` draws it offscreen from one of the scene's MJCF
cameras (`cam_left`, `cam_right`: franka_scene.cameras) or a free `overview` camera. The overlay is
projected in numpy with that camera's pinhole model (`view`: a franka_scene.cameras.Camera, K at the
render resolution and T_base_cam, OpenCV frame, pixel (i, j) covering [i, i + 1) x [j, j + 1)), so a
keypoint lands on the pixel `franka_scene.cameras.project` gives; tests/test_render.py checks that MuJoCo's
own image of a sphere agrees with that projection.

Output: GIF (imageio + pillow), or MP4 when imageio-ffmpeg is installed (`pip install imageio-ffmpeg`).

OpenGL: `coil_jax._platform` sets MUJOCO_GL=egl (and LIBGL_ALWAYS_SOFTWARE=1 on a machine without an
NVIDIA driver: Mesa's software rasteriser) unless the user set them, before `mujoco` is imported; if the
first EGL context fails and LIBGL_ALWAYS_SOFTWARE is unset, one retry uses software rendering. Close a
`FrameRenderer` (it is a context manager): a renderer left to the garbage collector prints an EGLError at
exit. When no context can be created at all, the videos fall back to matplotlib (a 3D scatter of the point
cloud and the keypoints, without the scene), with a one-line warning saying why; so does a dataset
without the scene fields (e.g. coil_jax.data.synthetic).
"""
from __future__ import annotations

import copy
import dataclasses
import os
import warnings
from typing import Mapping, Sequence

import numpy as np

from coil_jax.data import dataset as ds

DEFAULT_WIDTH, DEFAULT_HEIGHT = 640, 360
OVERVIEW = "overview"
# free overview camera: world look-at point (m), distance (m), azimuth and elevation (deg)
OVERVIEW_LOOKAT = (0.42, 0.0, 0.12)
OVERVIEW_DISTANCE = 1.35
OVERVIEW_AZIMUTH = 150.0
OVERVIEW_ELEVATION = -32.0

# tab10 (matplotlib's default cycle) as uint8: keypoint colours by slot
SLOT_COLOURS = np.array([[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
                         [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]],
                        np.uint8)
SPEC_COLOUR = (40, 120, 255)       # specified flow (spec c)
EXECUTED_COLOUR = (255, 140, 0)    # executed flow (ground-truth keypoints)
TRACKED_COLOUR = (255, 255, 255)   # tracked keypoints u
ACTION_COLOUR = (230, 20, 20)      # TCP target of the action


class NoGLError(RuntimeError):
    """No OpenGL context could be created for MuJoCo's offscreen renderer."""


# ---------------------------------------------------------------------------------------------- OpenGL
def _ensure_gl_platform() -> None:
    """`mujoco` imported before coil_jax chose MuJoCo's GLFW default (needs a display): switch its
    offscreen context to EGL when coil_jax._platform chose EGL for this process."""
    from coil_jax import _platform

    if not _platform.GL_DEFAULTED:
        return
    try:
        from mujoco.rendering.classic import gl_context
    except ImportError:
        return
    if getattr(gl_context, "_MUJOCO_GL", None) == "" and os.environ.get("MUJOCO_GL") == "egl":
        from mujoco.egl import GLContext

        gl_context.GLContext = GLContext


def _new_renderer(model, width: int, height: int):
    import mujoco

    _ensure_gl_platform()
    renderer_cls = getattr(mujoco, "Renderer", None)
    if renderer_cls is None:
        raise NoGLError(f"mujoco.Renderer is unavailable: MuJoCo's OpenGL bindings failed to import "
                        f"(MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r})")
    try:
        return renderer_cls(model, height, width)
    except Exception as first:  # noqa: BLE001 (GL errors come as several exception types)
        if os.environ.get("MUJOCO_GL") != "egl" or "LIBGL_ALWAYS_SOFTWARE" in os.environ:
            raise NoGLError(_describe(first)) from first
        # The EGL device display failed (e.g. a Mesa GPU driver without the device platform): retry once
        # with Mesa's software rasteriser.
        os.environ["LIBGL_ALWAYS_SOFTWARE"] = "1"
        try:
            import mujoco.egl as egl

            display = egl.EGL_DISPLAY
            if display is not None and not getattr(display, "value", display):  # EGL_NO_DISPLAY: initialise again
                egl.EGL_DISPLAY = None
        except Exception:  # noqa: BLE001
            pass
        try:
            return renderer_cls(model, height, width)
        except Exception as second:  # noqa: BLE001
            raise NoGLError(f"{_describe(first)}; with LIBGL_ALWAYS_SOFTWARE=1: {_describe(second)}") from second


def _describe(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    return f"{type(e).__name__}: {msg[0] if msg else ''}".strip(": ")


_GL_STATUS: list = []


def gl_error() -> str | None:
    """None when MuJoCo can create an offscreen OpenGL context in this process, else why not (cached)."""
    if not _GL_STATUS:
        try:
            import mujoco

            m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='0.1'/></worldbody></mujoco>")
            r = _new_renderer(m, 16, 16)
            r.close()
            _GL_STATUS.append(None)
        except Exception as e:  # noqa: BLE001
            _GL_STATUS.append(_describe(e) + f" (MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}, "
                              f"LIBGL_ALWAYS_SOFTWARE={os.environ.get('LIBGL_ALWAYS_SOFTWARE', '')!r})")
    return _GL_STATUS[0]


def _software_gl() -> bool:
    return os.environ.get("LIBGL_ALWAYS_SOFTWARE", "") not in ("", "0", "false")


# ---------------------------------------------------------------------------------------------- models
def _tuplify(v):
    return tuple(_tuplify(x) for x in v) if isinstance(v, list) else v


def scene_config_from_metadata(scene: Mapping):
    """franka_scene.scene.SceneConfig from metadata['scene']['scene_config'] (options this code no longer
    knows are dropped with a warning)."""
    from franka_scene import scene as scene_lib

    known = {f.name for f in dataclasses.fields(scene_lib.SceneConfig)}
    cfg = dict(scene["scene_config"])
    unknown = sorted(set(cfg) - known)
    if unknown:
        warnings.warn(f"scene config options {unknown} are unknown to franka_scene.scene.SceneConfig; ignored",
                      stacklevel=2)
    return scene_lib.SceneConfig(**{k: _tuplify(v) for k, v in cfg.items() if k in known})


def template_from_metadata(meta: Mapping):
    """(template MjModel, batch_model.FieldRows) of a dataset's scene; raises DatasetError if the template
    this code builds no longer matches the one the dataset was collected with (nq, row ids)."""
    from coil_jax.sim import batch_model
    from franka_scene import scene as scene_lib

    scene = meta.get("scene")
    if not scene:
        raise ds.DatasetError("metadata: field 'scene': missing (the dataset cannot be replayed in MuJoCo)")
    model = scene_lib.build_scene_model(scene_config_from_metadata(scene))
    layout = scene_lib.scene_layout(model)
    rows = batch_model.field_rows(model, layout.slot_geom_ids, layout.slot_body_ids)
    if model.nq != int(scene["nq"]):
        raise ds.DatasetError(f"metadata: field 'scene.nq': the dataset's model has nq = {scene['nq']}, the "
                              f"scene built by this code has {model.nq}")
    for k in ("geom", "body", "subtree", "dof"):
        if list(getattr(rows, k)) != list(scene["rows"][k]):
            raise ds.DatasetError(f"metadata: field 'scene.rows.{k}': differs from the rows of the scene built "
                                  "by this code (the slot template changed since collection)")
    return model, rows


def episode_model(template, rows, fields: Mapping[str, np.ndarray], env_index: int | None = None):
    """A C MjModel of one env: a copy of `template` with that env's randomised rows written in.

    fields: batch_model.SceneFields of one env ([rows, ...]), or of a batch with `env_index`."""
    from coil_jax.sim import batch_model

    return batch_model.apply_fields_to_mjmodel(copy.deepcopy(template), rows, fields, env_index)


# ---------------------------------------------------------------------------------------------- cameras
def overview_camera(lookat=OVERVIEW_LOOKAT, distance=OVERVIEW_DISTANCE, azimuth=OVERVIEW_AZIMUTH,
                    elevation=OVERVIEW_ELEVATION):
    """A free mujoco.MjvCamera looking at the workspace from the front (world frame, deg)."""
    import mujoco

    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = lookat
    cam.distance, cam.azimuth, cam.elevation = float(distance), float(azimuth), float(elevation)
    return cam


def _base_pose(model, data, base_body: str):
    import mujoco

    b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, base_body)
    if b < 0:
        return np.zeros(3), np.eye(3)
    return np.array(data.xpos[b]), np.array(data.xmat[b]).reshape(3, 3)


def _camera(name, width, height, K, R_world_cv, p_world, base_pos, base_rot):
    from franka_scene import cameras as cam_lib

    T = np.eye(4)
    T[:3, :3] = base_rot.T @ R_world_cv
    T[:3, 3] = base_rot.T @ (p_world - base_pos)
    return cam_lib.Camera(str(name), int(width), int(height), np.asarray(K, float), T)


def mjcf_camera_view(model, data, cam_id: int, width: int, height: int, base_body: str = "fr3_link0"):
    """Pinhole view (franka_scene.cameras.Camera, base frame) of the MJCF camera `cam_id` rendered at
    width x height: MuJoCo's fovy is vertical, pixels square, principal point at the image centre."""
    import mujoco

    if np.any(model.cam_sensorsize[cam_id] > 0):
        raise ValueError(f"camera {cam_id}: cameras with sensorsize/focal intrinsics are not supported")
    f = 0.5 * height / np.tan(np.radians(model.cam_fovy[cam_id]) / 2)
    K = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    R_cv = np.array(data.cam_xmat[cam_id]).reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, cam_id) or f"camera{cam_id}"
    return _camera(name, width, height, K, R_cv, np.array(data.cam_xpos[cam_id]), *_base_pose(model, data, base_body))


def gl_camera_view(scene, width: int, height: int, base_pos=np.zeros(3), base_rot=np.eye(3), name=OVERVIEW):
    """Pinhole view of what mujoco.Renderer drew after `update_scene`: the mono camera is the average of the
    scene's two eyes (mjv_averageCamera), its frustum gives K (frustum_width 0 = from the aspect ratio)."""
    import mujoco

    gl = mujoco.mjv_averageCamera(scene.camera[0], scene.camera[1])
    if gl.orthographic:
        raise ValueError("orthographic cameras are not supported")
    fwd, up = np.array(gl.forward, float), np.array(gl.up, float)
    right = np.cross(fwd, up)
    near, top, bottom = float(gl.frustum_near), float(gl.frustum_top), float(gl.frustum_bottom)
    half_w = float(gl.frustum_width) if gl.frustum_width > 0 else 0.5 * width / height * (top - bottom)
    centre = float(gl.frustum_center)
    K = np.array([[width * near / (2 * half_w), 0.0, width * (half_w - centre) / (2 * half_w)],
                  [0.0, height * near / (top - bottom), height * top / (top - bottom)],
                  [0.0, 0.0, 1.0]])
    R_cv = np.stack([right, -up, fwd], axis=1)
    return _camera(name, width, height, K, R_cv, np.array(gl.pos, float), np.asarray(base_pos, float),
                   np.asarray(base_rot, float))


class FrameRenderer:
    """Offscreen frames of one MjModel at given qpos from one camera; use as a context manager.

        with FrameRenderer(model, 640, 360, camera="cam_left") as fr:
            img = fr.render(qpos)      # [H, W, 3] uint8
            fr.view                    # franka_scene.cameras.Camera of that frame (base frame)

    camera: an MJCF camera name or id, "overview" (the free overview camera) or a mujoco.MjvCamera.
    shadows: None = on unless rendering in software (Mesa swrast draws shadows ~8x slower).
    Raises NoGLError when no OpenGL context can be created.
    """

    def __init__(self, model, width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT, camera=OVERVIEW,
                 shadows: bool | None = None, base_body: str = "fr3_link0"):
        import mujoco

        self.model = model
        self.width, self.height = int(width), int(height)
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), self.width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), self.height)
        self.data = mujoco.MjData(model)
        self.base_body = base_body
        self.cam_id = -1
        if isinstance(camera, str) and camera == OVERVIEW:
            self.camera = overview_camera()
        elif isinstance(camera, (str, int, np.integer)):
            cid = camera if not isinstance(camera, str) else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
            if not 0 <= int(cid) < model.ncam:
                names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
                raise ValueError(f"camera {camera!r}: expected one of {names + [OVERVIEW]}")
            self.cam_id = int(cid)
            self.camera = self.cam_id
        else:
            self.camera = camera
        self.shadows = (not _software_gl()) if shadows is None else bool(shadows)
        self._renderer = _new_renderer(model, self.width, self.height)
        self.view = None

    def render(self, qpos) -> np.ndarray:
        import mujoco

        q = np.asarray(qpos, np.float64)
        if q.shape != (self.model.nq,):
            raise ValueError(f"qpos: expected shape [{self.model.nq}], got {list(q.shape)}")
        self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        r = self._renderer
        r.update_scene(self.data, camera=self.camera)
        if not self.shadows:
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
                r.scene.flags[flag] = 0
        img = r.render()
        if self.cam_id >= 0:
            self.view = mjcf_camera_view(self.model, self.data, self.cam_id, self.width, self.height, self.base_body)
        else:
            self.view = gl_camera_view(r.scene, self.width, self.height,
                                       *_base_pose(self.model, self.data, self.base_body))
        return np.ascontiguousarray(img)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------------------------------- drawing
def project(view, points) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame points (..., 3) -> pixel uv (..., 2) and `ok` (...,): in front of the camera."""
    from franka_scene import cameras as cam_lib

    uv, depth = cam_lib.project(np.asarray(points, float), view)
    return uv, depth > 1e-3


def _clip(img, uv, r):
    h, w = img.shape[:2]
    u, v = float(uv[0]), float(uv[1])
    if not (np.isfinite(u) and np.isfinite(v)) or u < -r or v < -r or u > w + r or v > h + r:
        return None
    i0, i1 = max(int(np.floor(u - r)), 0), min(int(np.ceil(u + r)) + 1, w)
    j0, j1 = max(int(np.floor(v - r)), 0), min(int(np.ceil(v + r)) + 1, h)
    if i0 >= i1 or j0 >= j1:
        return None
    jj, ii = np.mgrid[j0:j1, i0:i1]
    return (j0, j1, i0, i1), np.hypot(ii + 0.5 - u, jj + 0.5 - v)


def draw_disk(img: np.ndarray, uv, radius: float, colour) -> None:
    """Fill the pixels whose centres lie within `radius` of uv (continuous pixel coordinates), in place."""
    c = _clip(img, uv, radius)
    if c is not None:
        (j0, j1, i0, i1), d = c
        img[j0:j1, i0:i1][d <= radius] = colour


def draw_ring(img: np.ndarray, uv, radius: float, colour, width: float = 1.2) -> None:
    c = _clip(img, uv, radius + width / 2)
    if c is not None:
        (j0, j1, i0, i1), d = c
        img[j0:j1, i0:i1][np.abs(d - radius) <= width / 2] = colour


def draw_cross(img: np.ndarray, uv, size: float, colour, width: float = 1.0) -> None:
    c = _clip(img, uv, size)
    if c is not None:
        (j0, j1, i0, i1), _ = c
        jj, ii = np.mgrid[j0:j1, i0:i1]
        du, dv = ii + 0.5 - uv[0], jj + 0.5 - uv[1]
        on = ((np.abs(du - dv) <= width) | (np.abs(du + dv) <= width)) & (np.maximum(np.abs(du), np.abs(dv)) <= size)
        img[j0:j1, i0:i1][on] = colour


def draw_polylines(img: np.ndarray, lines: Sequence[tuple[np.ndarray, np.ndarray]], width: int = 2) -> np.ndarray:
    """Polylines [(uv [n, 2], colour)] (segments with a non-finite end are skipped); returns the image."""
    from PIL import Image, ImageDraw

    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    for uv, colour in lines:
        uv = np.asarray(uv, float) - 0.5  # PIL puts pixel (i, j)'s centre at (i, j)
        for a, b in zip(uv[:-1], uv[1:]):
            if np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.max(np.abs(np.r_[a, b])) < 1e5:
                draw.line([tuple(a), tuple(b)], fill=tuple(int(x) for x in colour), width=width)
    img[...] = np.asarray(pil)
    return img


def draw_text(img: np.ndarray, text: str, xy=(4, 3), colour=(255, 255, 255)) -> np.ndarray:
    """Caption with a dark shadow (PIL's default font), in place."""
    from PIL import Image, ImageDraw

    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    draw.text((xy[0] + 1, xy[1] + 1), text, fill=(0, 0, 0))
    draw.text(xy, text, fill=tuple(colour))
    img[...] = np.asarray(pil)
    return img


def _projected(view, pts):
    uv, ok = project(view, pts)
    return np.where(ok[..., None], uv, np.nan)


def draw_dataset_overlay(img: np.ndarray, view, keypoints: np.ndarray, t: int, keypoint_slot=None,
                         visibility=None, action=None, flow_horizon: int = 10, radius: float = 3.0) -> np.ndarray:
    """Frame t of a dataset episode: keypoints [T, M, 3] (base frame) as dots coloured by slot (hollow when
    visibility [T, M, C] says no camera sees it), their flows over frames t..t+flow_horizon as polylines,
    and the action's TCP target (action [10], base frame) as a red cross. In place; returns img."""
    kp = np.asarray(keypoints, float)
    T, M = kp.shape[:2]
    slot = np.zeros(M, int) if keypoint_slot is None else np.asarray(keypoint_slot, int)
    colours = SLOT_COLOURS[slot % len(SLOT_COLOURS)]
    uv = _projected(view, kp[t:min(T, t + flow_horizon + 1)])  # [h, M, 2]
    if uv.shape[0] > 1:
        draw_polylines(img, [(uv[:, m], colours[m]) for m in range(M)], width=2)
    vis = np.ones(M, bool) if visibility is None else np.asarray(visibility[t]).reshape(M, -1).any(-1)
    for m in range(M):
        if vis[m]:
            draw_disk(img, uv[0, m], radius + 1, (0, 0, 0))
            draw_disk(img, uv[0, m], radius, colours[m])
        else:
            draw_ring(img, uv[0, m], radius, colours[m])
    if action is not None:
        a_uv = _projected(view, np.asarray(action, float)[:3])
        draw_cross(img, a_uv, 5, ACTION_COLOUR, width=1.0)
    return img


def draw_eval_overlay(img: np.ndarray, view, spec_targets: np.ndarray, executed: np.ndarray, t: int,
                      tracked: np.ndarray | None = None, radius: float = 3.0) -> np.ndarray:
    """Frame t of an evaluation episode: the specified flow (spec_targets c [H, K, 3], blue: polyline, a dot
    per step, a cross at the goal), the executed flow (executed [T, K, 3] ground-truth keypoints, orange:
    the path up to t and a dot at t) and the tracked keypoints u (tracked [T, K, 3], white rings). In place."""
    c = _projected(view, spec_targets)                   # [H, K, 2]
    x = _projected(view, np.asarray(executed)[:t + 1])   # [t+1, K, 2]
    K = c.shape[1]
    draw_polylines(img, [(c[:, k], SPEC_COLOUR) for k in range(K)], width=2)
    for k in range(K):
        for j in range(c.shape[0] - 1):
            draw_disk(img, c[j, k], 1.5, SPEC_COLOUR)
        draw_cross(img, c[-1, k], 4, SPEC_COLOUR, width=1.0)
    if x.shape[0] > 1:
        draw_polylines(img, [(x[:, k], EXECUTED_COLOUR) for k in range(K)], width=1)  # thinner: spec shows beneath
    for k in range(K):
        draw_disk(img, x[-1, k], radius + 1, (0, 0, 0))
        draw_disk(img, x[-1, k], radius, EXECUTED_COLOUR)
    if tracked is not None:
        u = _projected(view, np.asarray(tracked)[t])
        for k in range(K):
            draw_ring(img, u[k], radius + 2, TRACKED_COLOUR, width=1.0)
    return img


# ---------------------------------------------------------------------------------------------- video files
def _check_video_path(path: str) -> None:
    ext = os.path.splitext(path)[1].lower()
    if ext == ".gif":
        return
    if ext in (".mp4", ".mov", ".mkv", ".avi", ".webm"):
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ValueError(f"{path}: writing {ext} needs imageio-ffmpeg (pip install imageio-ffmpeg); "
                             "or write a .gif") from None
        return
    raise ValueError(f"{path}: expected a .gif or .mp4 file name")


def write_video(path: str, frames: Sequence[np.ndarray], fps: float) -> str:
    """GIF (looping) or MP4 (imageio-ffmpeg) of uint8 frames [H, W, 3]; returns path."""
    import imageio.v3 as iio

    _check_video_path(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    frames = np.stack([np.asarray(f, np.uint8) for f in frames])
    if path.lower().endswith(".gif"):
        iio.imwrite(path, frames, extension=".gif", duration=1000.0 / fps, loop=0)
    else:
        # macro_block_size 1: any frame size (the default pads to multiples of 16, with a warning)
        iio.imwrite(path, frames, plugin="FFMPEG", fps=fps, macro_block_size=1)
    return path


def _fallback_warning(why: str) -> None:
    warnings.warn(f"coil_jax.data.render: {why}; drawing the matplotlib point-cloud view instead", stacklevel=3)


# ---------------------------------------------------------------------------------------------- datasets
def render_episode(root: str, episode: int, out_path: str, stride: int = 2, flow_horizon: int = 10,
                   fps: float | None = None, camera=OVERVIEW, width: int = DEFAULT_WIDTH,
                   height: int = DEFAULT_HEIGHT, frames: Sequence[int] | None = None,
                   backend: str = "auto") -> str:
    """Video of dataset episode `episode` (0-based over all shards) at `out_path` (.gif, or .mp4 with
    imageio-ffmpeg); returns out_path.

    Every `stride`-th frame (or exactly `frames`), rendered from `camera` ("overview", "cam_left",
    "cam_right") at width x height, with the keypoints and flows of `draw_dataset_overlay`. fps None =
    real time (1 / (ctrl_dt * stride)). backend: "auto" (MuJoCo; matplotlib with a warning when no OpenGL
    context can be created or the dataset has no scene fields), "mujoco" (raise instead) or "matplotlib".
    """
    if backend not in ("auto", "mujoco", "matplotlib"):
        raise ValueError(f"backend: expected 'auto', 'mujoco' or 'matplotlib', got {backend!r}")
    _check_video_path(out_path)
    d = ds.Dataset(root)
    ep = d.episode(int(episode))
    T = ep["keypoints"].shape[0]
    idx = list(range(0, T, max(int(stride), 1))) if frames is None else [int(t) for t in frames]
    if any(not 0 <= t < T for t in idx):
        raise IndexError(f"frames {idx}: the episode has {T} frames")
    ctrl_dt = float(d.metadata.get("ctrl_dt", 0.05))
    fps = fps or max(1.0, 1.0 / (ctrl_dt * max(int(stride), 1)))
    title = f"episode {episode} ({['random 6-DoF', 'tool use'][int(ep['primitive'])]})"
    if backend != "matplotlib":
        why = None
        if "qpos" not in ep or not d.metadata.get("scene"):
            why = "the dataset has no qpos / scene fields (not collected in MuJoCo)"
        elif gl_error() is not None:
            why = f"no OpenGL context ({gl_error()})"
        if why is None:
            template, rows = template_from_metadata(d.metadata)
            model = episode_model(template, rows, ds.episode_scene_fields(ep))
            images = []
            with FrameRenderer(model, width, height, camera) as fr:
                for t in idx:
                    img = fr.render(ep["qpos"][t])
                    draw_dataset_overlay(img, fr.view, ep["keypoints"], t, ep["keypoint_slot"], ep["visibility"],
                                         ep["actions"][t], flow_horizon)
                    images.append(draw_text(img, f"{title} frame {t}/{T}  [{fr.view.name}]"))
            return write_video(out_path, images, fps)
        if backend == "mujoco":
            raise NoGLError(why)
        _fallback_warning(why)
    return write_video(out_path, _pointcloud_frames(ep, idx, flow_horizon, title), fps)


def _matplotlib_frames(idx: Sequence[int], draw, figsize) -> list[np.ndarray]:
    """RGB frames of a matplotlib 3D axes, one per t in idx; draw(ax, t) fills the axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = []
    fig = plt.figure(figsize=figsize, dpi=80)
    try:
        for t in idx:
            fig.clf()
            draw(fig.add_subplot(projection="3d"), t)
            fig.canvas.draw()
            out.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    finally:
        plt.close(fig)
    return out


def _pointcloud_frames(ep: Mapping[str, np.ndarray], idx: Sequence[int], flow_horizon: int, title: str):
    """The fallback: matplotlib 3D scatter of the fused point cloud (grey), keypoints by slot (hollow =
    occluded), their flows, and the action's TCP target (red x)."""
    T = ep["keypoints"].shape[0]
    colours = SLOT_COLOURS[np.asarray(ep["keypoint_slot"]) % len(SLOT_COLOURS)] / 255.0
    lo = np.minimum(ep["keypoints"].reshape(-1, 3).min(0), [0.1, -0.5, 0.0])
    hi = np.maximum(ep["keypoints"].reshape(-1, 3).max(0), [0.9, 0.5, 0.4])

    def draw(ax, t):
        pts = ep["points"][t][ep["points_mask"][t]].astype(np.float32)
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=1, c="0.6")
        kp = ep["keypoints"][t]
        vis = ep["visibility"][t].any(-1)
        ax.scatter(kp[vis, 0], kp[vis, 1], kp[vis, 2], s=12, c=colours[vis])
        ax.scatter(kp[~vis, 0], kp[~vis, 1], kp[~vis, 2], s=12, facecolors="none", edgecolors=colours[~vis])
        fut = ep["keypoints"][t:min(T, t + flow_horizon + 1)]
        for m in range(kp.shape[0]):
            ax.plot(fut[:, m, 0], fut[:, m, 1], fut[:, m, 2], c=colours[m], lw=1)
        a = ep["actions"][t]
        ax.scatter([a[0]], [a[1]], [a[2]], marker="x", c="r", s=30)
        ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[1], hi[1]), ax.set_zlim(lo[2], hi[2])
        ax.set_title(f"{title} frame {t}/{T} (point cloud)", fontsize=9)

    return _matplotlib_frames(idx, draw, (6, 5))


# ---------------------------------------------------------------------------------------------- evaluation
def _eval_arrays(record: Mapping, e: int):
    km = np.asarray(record["spec_keypoint_mask"][e], bool)
    sm = np.asarray(record["spec_step_mask"][e], bool)
    targets = np.asarray(record["spec_targets"][e])[sm][:, km]           # [H, K, 3]
    executed = np.asarray(record["keypoints"][e])[:, km]                 # [T, K, 3]
    tracked = np.asarray(record["tracked"][e])[:, km] if "tracked" in record else None
    return targets, executed, tracked


def render_eval_episode(out_path: str, record: Mapping, env_index: int, template=None, rows=None,
                        camera=OVERVIEW, stride: int = 2, fps: float | None = None, ctrl_dt: float = 0.05,
                        width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT, title: str = "",
                        backend: str = "auto") -> str:
    """Video of env `env_index` of an evaluation batch's records (coil_jax.eval.rollout.Evaluator.run_policy:
    qpos [E, T, nq] aligned with keypoints [E, T, K, 3], tracked, spec_targets / masks, scene_fields) with
    the specified and the executed flow (`draw_eval_overlay`). template, rows: the env's template MjModel
    and batch_model.FieldRows (Evaluator.env.mj_model / .rows); None, or no OpenGL: the matplotlib fallback."""
    if backend not in ("auto", "mujoco", "matplotlib"):
        raise ValueError(f"backend: expected 'auto', 'mujoco' or 'matplotlib', got {backend!r}")
    _check_video_path(out_path)
    e = int(env_index)
    targets, executed, tracked = _eval_arrays(record, e)
    T = executed.shape[0]
    idx = list(range(0, T, max(int(stride), 1)))
    fps = fps or max(1.0, 1.0 / (ctrl_dt * max(int(stride), 1)))
    if backend != "matplotlib":
        why = None
        if template is None or rows is None or "qpos" not in record or "scene_fields" not in record:
            why = "no scene model / qpos / scene_fields given for the episode"
        elif gl_error() is not None:
            why = f"no OpenGL context ({gl_error()})"
        if why is None:
            model = episode_model(template, rows, record["scene_fields"], e)
            images = []
            with FrameRenderer(model, width, height, camera) as fr:
                for t in idx:
                    img = fr.render(np.asarray(record["qpos"][e, t]))
                    draw_eval_overlay(img, fr.view, targets, executed, t, tracked)
                    draw_text(img, f"{title} t = {t}/{T}  spec c (blue)  executed (orange)  tracked u (white)".strip())
                    images.append(img)
            return write_video(out_path, images, fps)
        if backend == "mujoco":
            raise NoGLError(why)
        _fallback_warning(why)
    return write_video(out_path, _eval_plot_frames(record, e, idx, targets, executed, tracked), fps)


def _eval_plot_frames(record, e, idx, targets, executed, tracked):
    """The fallback: matplotlib 3D plot of the specified flow (dashed), the executed keypoints (solid),
    the tracked keypoints (red) and the TCP path (dotted)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tcp = np.asarray(record["tcp"][e]) if "tcp" in record else np.zeros((executed.shape[0], 3))
    allp = np.concatenate([targets.reshape(-1, 3), executed.reshape(-1, 3), tcp])
    lo, hi = allp.min(0) - 0.02, allp.max(0) + 0.02
    colours = plt.cm.viridis(np.linspace(0, 1, targets.shape[1]))

    def draw(ax, t):
        ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[1], hi[1]), ax.set_zlim(lo[2], hi[2])
        ax.set_xlabel("x"), ax.set_ylabel("y"), ax.set_zlabel("z")
        for k in range(targets.shape[1]):
            ax.plot(*targets[:, k].T, "--", color=colours[k], lw=1)
            ax.scatter(*targets[-1, k], color=colours[k], marker="x", s=12)
            ax.plot(*executed[:t + 1, k].T, "-", color=colours[k], lw=1.5)
        if tracked is not None:
            ax.scatter(*tracked[t].T, color="red", s=6)
        ax.plot(*tcp[:t + 1].T, "k:", lw=1)
        ax.set_title(f"t = {t}  specified (dashed) vs executed (solid)", fontsize=8)

    return _matplotlib_frames(idx, draw, (5, 4))
