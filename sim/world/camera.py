"""Cameras of the simulated Panda: presets, their optics, and PyBullet's own software renderer.

A camera is ``NAME:WIDTHxHEIGHT@HZ`` on the command line (:func:`parse_camera_spec`), NAME one of
:data:`PRESETS`. Every camera is an ideal pinhole with square pixels and no distortion:

    fy = (H / 2) / tan(fov_y / 2),   fx = fy,   cx = (W - 1) / 2,   cy = (H - 1) / 2

(OpenCV/ROS pixel convention: the centre of pixel (0, 0) is at (0, 0); the principal ray hits the
image centre). Its frame is the *optical* frame of ROS (z forward, x right, y down in the image), so
a world point ``p`` seen in the camera pose ``(t, R)`` (optical frame in the world) lands at pixel

    (u, v) = (fx X / Z + cx, fy Y / Z + cy),   (X, Y, Z) = Rᵀ (p − t).

The presets (poses of the optical frame in their parent frame, metres; rotations are look-ats):

- ``scene``: fixed in ``world`` at (1.35, 0.65, 1.05), looking at (0.36, 0.0, 0.33) — the workspace in
  front of the robot, the arm and the task's target; 55° vertical field of view.
- ``wrist``: on ``panda_hand`` at (0.075, 0.0, 0.015) in the hand frame (beside the flange, as a wrist
  camera sits on a real hand), looking at (0.0, 0.0, 0.22) — past the finger tips, along the gripper;
  image "up" is the hand's +x; 75° vertical field of view.

:class:`CameraRig` renders with PyBullet's TinyRenderer (a CPU rasteriser: no GPU, no display, the
same pixels on every machine) in a PyBullet DIRECT client of its own, holding a visual copy of the
world — table, floor, the Panda with its visual meshes, the task's target — posed from joint angles
only: it never touches the robot's physics client and is fed by published states. The rig is what
the camera process of :mod:`sim.faces.camera` runs, and what tests use to render a state again.
"""

from __future__ import annotations

import io
import math
import re
from dataclasses import dataclass
from typing import Sequence

import numpy as np

MAX_PIXELS = 1920 * 1080          # per image: the software renderer's time grows with it
MIN_WIDTH, MIN_HEIGHT = 64, 48    # SVT-AV1 (LeRobot's codec) crashed its process on 16x16 frames; 64x48 encodes
MAX_CAMERA_RATE = 60.0            # Hz
JPEG_QUALITY = 90
CAMERA_FRAME_SUFFIX = "_camera"   # optical frame of camera NAME: NAME_camera
FLOOR_Z = -0.75                   # m: the floor's top, under the table
FLOOR_HALF = 3.0                  # m: the floor's half side, about the world origin
FLOOR_RGBA = (0.42, 0.44, 0.48, 1.0)


class CameraSpecError(ValueError):
    """A camera spec that cannot be used; the message is one line naming the spec."""


@dataclass(frozen=True)
class CameraPreset:
    """Where a camera sits and how wide it sees: the optical frame's pose in ``parent``."""

    name: str
    parent: str                                    # "world" or a link name of the Panda
    translation: tuple[float, float, float]        # m, in the parent frame
    rotation: tuple[float, float, float, float]    # x, y, z, w: optical frame axes in the parent frame
    fov_y_deg: float
    near: float = 0.02                             # m: clipping planes of the renderer
    far: float = 6.0
    description: str = ""

    @property
    def frame_id(self) -> str:
        return self.name + CAMERA_FRAME_SUFFIX


def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float]) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of an optical frame at ``eye`` looking at ``target``, image-up along ``up``."""
    z = np.asarray(target, dtype=float) - np.asarray(eye, dtype=float)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=float))        # right = forward × up (y is down)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return _quat_from_matrix(np.column_stack([x, y, z]))


def _quat_from_matrix(m: np.ndarray) -> tuple[float, float, float, float]:
    """Rotation matrix -> unit quaternion (x, y, z, w) (Shepperd's method, the stable branch)."""
    t = float(np.trace(m))
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k]) * 2
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (m[j, i] + m[i, j]) / s
        v[k] = (m[k, i] + m[i, k]) / s
        q = (v[0], v[1], v[2], (m[k, j] - m[j, k]) / s)
    n = math.sqrt(sum(c * c for c in q))
    return tuple(float(c / n) for c in q)    # type: ignore[return-value]


def quat_matrix(q: Sequence[float]) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> 3x3 rotation matrix."""
    x, y, z, w = (float(c) for c in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


_SCENE_EYE, _SCENE_TARGET = (1.35, 0.65, 1.05), (0.36, 0.0, 0.33)
_WRIST_EYE, _WRIST_TARGET = (0.075, 0.0, 0.015), (0.0, 0.0, 0.22)

PRESETS: dict[str, CameraPreset] = {
    "scene": CameraPreset("scene", "world", _SCENE_EYE, look_at(_SCENE_EYE, _SCENE_TARGET, (0.0, 0.0, 1.0)),
                          fov_y_deg=55.0, near=0.1,
                          description="fixed on the workspace, in front of and beside the robot"),
    "wrist": CameraPreset("wrist", "panda_hand", _WRIST_EYE, look_at(_WRIST_EYE, _WRIST_TARGET, (1.0, 0.0, 0.0)),
                          fov_y_deg=75.0, near=0.01,
                          description="on the hand, looking along the gripper past the finger tips"),
}


@dataclass(frozen=True)
class CameraSpec:
    """One camera asked for: a preset, an image size and a rate."""

    name: str
    width: int
    height: int
    rate: float          # Hz

    @property
    def preset(self) -> CameraPreset:
        return PRESETS[self.name]

    @property
    def frame_id(self) -> str:
        return self.preset.frame_id

    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels (module docstring)."""
        fy = (self.height / 2.0) / math.tan(math.radians(self.preset.fov_y_deg) / 2.0)
        return fy, fy, (self.width - 1) / 2.0, (self.height - 1) / 2.0

    def __str__(self) -> str:
        return f"{self.name}:{self.width}x{self.height}@{self.rate:g}"


def size_ok(width: int, height: int) -> bool:
    """An image size the renderer and the video encoders take: even, at least 64x48, at most MAX_PIXELS."""
    return (width >= MIN_WIDTH and height >= MIN_HEIGHT and width * height <= MAX_PIXELS
            and width % 2 == 0 and height % 2 == 0)


_SPEC = re.compile(r"^([a-z][a-z0-9_]*):(\d{1,5})x(\d{1,5})@([0-9]*\.?[0-9]+)$")


def parse_camera_spec(text: str) -> CameraSpec:
    """``NAME:WIDTHxHEIGHT@HZ`` -> :class:`CameraSpec`; :class:`CameraSpecError` (one line) otherwise."""
    m = _SPEC.match(text.strip())
    if m is None:
        raise CameraSpecError(f"camera {text[:60]!r}: expected NAME:WIDTHxHEIGHT@HZ, e.g. scene:320x240@15 "
                              f"(NAME one of {', '.join(PRESETS)})")
    name, w, h, hz = m.group(1), int(m.group(2)), int(m.group(3)), float(m.group(4))
    if name not in PRESETS:
        raise CameraSpecError(f"camera {text!r}: no preset {name!r} (presets: {', '.join(PRESETS)})")
    if not size_ok(w, h):
        raise CameraSpecError(f"camera {text!r}: {w}x{h} must be even sizes of at least {MIN_WIDTH}x{MIN_HEIGHT} "
                              f"and at most {MAX_PIXELS} pixels (what the video encoders take)")
    if not 0 < hz <= MAX_CAMERA_RATE:
        raise CameraSpecError(f"camera {text!r}: rate {hz:g} Hz must be in (0, {MAX_CAMERA_RATE:g}]")
    return CameraSpec(name, w, h, hz)


def parse_camera_specs(texts: Sequence[str]) -> list[CameraSpec]:
    """Several specs; a camera name given twice is an error (its topics would clash)."""
    specs = [parse_camera_spec(t) for t in texts]
    names = [s.name for s in specs]
    for n in names:
        if names.count(n) > 1:
            raise CameraSpecError(f"camera {n!r} given {names.count(n)} times: one spec per camera")
    return specs


def task_target(task: str | None) -> list[float] | None:
    """The target a task's cameras show (a red sphere), None without a task; ValueError for an unknown task."""
    if task is None:
        return None
    from sim.world.tasks import get_task
    return get_task(task).target.tolist()


def camera_transform(preset: CameraPreset) -> tuple[str, str, list[float], list[float]]:
    """(parent, child, translation, rotation) of the camera's optical frame, for ``/tf``."""
    return preset.parent, preset.frame_id, list(preset.translation), list(preset.rotation)


def encode_jpeg(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """(H, W, 3) uint8 -> JPEG bytes (Pillow; 4:2:0, as video codecs subsample too)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb, "RGB").save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG bytes -> (H, W, 3) uint8; ``ValueError`` for bytes that are not an image."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            if im.format != "JPEG":
                raise ValueError(f"not a JPEG image ({im.format})")
            return np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, OSError, Image.DecompressionBombError) as e:
        raise ValueError(f"not a decodable image ({type(e).__name__})") from None


class CameraRig:
    """A visual copy of the world, posed from joint angles, that renders the given cameras.

    Owns a PyBullet DIRECT client (made in the constructor: use the rig from one thread). ``render(q)``
    returns an (H, W, 3) uint8 image per camera, deterministic for the same ``q``.

    The table and the floor are painted, not drawn: TinyRenderer's time grows with the pixels each
    triangle covers, hidden ones included, and the two boxes behind everything cost most of a frame
    (``bench/results/experiments.md``). Without shadows a box
    face renders as one colour (TinyRenderer's light is fixed in the world), so each pixel no drawn body
    covers gets the colour of the nearest face of :func:`scene_boxes` its ray meets — the colour TinyRenderer
    itself gives that face, read once at start-up (:func:`face_colours`); the image is the one the boxes
    gave but for pixels along their edges (a test compares them). A camera fixed in the world paints its
    background once. What is painted is always behind what is drawn: the arm stays above the table top
    and the floor."""

    def __init__(self, cameras: Sequence[CameraSpec], target: Sequence[float] | None = None):
        import pybullet as pb
        import pybullet_data

        from sim.world.panda import ARM_JOINTS, FINGER_JOINTS, FINGER_OPENING, URDF

        self.cameras = list(cameras)
        self._pb = pb
        self.painted = scene_boxes()
        clear, faces = face_colours(self.painted)
        # RGBA pixels packed in uint32, as the renderer returns them: index 1 + nearest_faces()
        rgb = np.vstack([clear[None], faces.reshape(-1, 3)])
        self._palette = np.hstack([rgb, np.full((len(rgb), 1), 255, np.uint8)]).view(np.uint32).ravel()
        self.client = c = pb.connect(pb.DIRECT)
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        # visual bodies only (mass 0, no collision shape): nothing here simulates
        if target is not None:
            sphere = pb.createVisualShape(pb.GEOM_SPHERE, radius=0.015, rgbaColor=[0.9, 0.15, 0.15, 1.0],
                                          physicsClientId=c)
            pb.createMultiBody(0.0, -1, sphere, basePosition=[float(v) for v in target], physicsClientId=c)
        # the collision meshes, drawn: the visual ones cost TinyRenderer ~30 ms a frame more (their triangles)
        self.body = pb.loadURDF(URDF, [0.0, 0.0, 0.0], useFixedBase=True, flags=pb.URDF_IGNORE_VISUAL_SHAPES,
                                physicsClientId=c)
        self._arm, self._fingers, self._opening = ARM_JOINTS, FINGER_JOINTS, FINGER_OPENING
        links = {pb.getJointInfo(self.body, j, physicsClientId=c)[12].decode(): j
                 for j in range(pb.getNumJoints(self.body, physicsClientId=c))}
        self._link_of = {}
        for cam in self.cameras:
            parent = cam.preset.parent
            if parent != "world" and parent not in links:
                raise CameraSpecError(f"camera {cam.name}: the Panda has no link {parent!r}")
            self._link_of[cam.name] = links.get(parent)
        self._rays = {cam.name: pixel_rays(cam) for cam in self.cameras}
        self._background = {cam.name: self.background(cam, *self.camera_pose(cam))     # painted once
                            for cam in self.cameras if self._link_of[cam.name] is None}
        self._proj = {cam.name: pb.computeProjectionMatrixFOV(cam.preset.fov_y_deg, cam.width / cam.height,
                                                              cam.preset.near, cam.preset.far)
                      for cam in self.cameras}

    def pose_joints(self, q: Sequence[float]) -> None:
        pb, c = self._pb, self.client
        if len(q) != len(self._arm):
            raise ValueError(f"expected {len(self._arm)} joint angles, got {len(q)}")
        for j, v in zip(self._arm, q):
            pb.resetJointState(self.body, j, float(v), physicsClientId=c)
        for j in self._fingers:
            pb.resetJointState(self.body, j, self._opening, physicsClientId=c)

    def camera_pose(self, cam: CameraSpec) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and rotation matrix (3, 3) of the camera's optical frame, as posed now."""
        pb, p = self._pb, cam.preset
        link = self._link_of[cam.name]
        if link is None:
            return np.asarray(p.translation, dtype=float), quat_matrix(p.rotation)
        s = pb.getLinkState(self.body, link, computeForwardKinematics=1, physicsClientId=self.client)
        pos, orn = pb.multiplyTransforms(s[4], s[5], p.translation, p.rotation)
        return np.asarray(pos, dtype=float), quat_matrix(orn)

    def render_one(self, cam: CameraSpec) -> np.ndarray:
        """(H, W, 3) uint8 of camera ``cam`` for the joints posed last."""
        pb = self._pb
        eye, rot = self.camera_pose(cam)
        view = pb.computeViewMatrix(eye.tolist(), (eye + rot[:, 2]).tolist(), (-rot[:, 1]).tolist())
        w, h, rgba, _, seg = pb.getCameraImage(cam.width, cam.height, view, self._proj[cam.name],
                                               renderer=pb.ER_TINY_RENDERER, shadow=0, physicsClientId=self.client)
        drawn = np.ascontiguousarray(rgba, dtype=np.uint8).reshape(h, w, 4).view(np.uint32)[:, :, 0]
        background = self._background.get(cam.name)
        if background is None:
            background = self.background(cam, eye, rot)
        empty = np.asarray(seg).reshape(h, w) < 0                    # pixels no drawn body covers
        return np.where(empty, background, drawn).view(np.uint8).reshape(h, w, 4)[:, :, :3].copy()

    def background(self, cam: CameraSpec, eye: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """(H, W) RGBA packed in uint32: what camera ``cam`` at pose (eye, rot) sees of the painted boxes."""
        faces = nearest_faces(world_rays(self._rays[cam.name], rot), eye, self.painted)
        return self._palette[faces + 1].reshape(cam.height, cam.width)

    def render(self, q: Sequence[float], names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Pose the arm at ``q`` (7 joint angles) and render the cameras ``names`` (default: all)."""
        self.pose_joints(q)
        return {cam.name: self.render_one(cam) for cam in self.cameras if names is None or cam.name in names}

    def close(self) -> None:
        if self.client >= 0:
            self._pb.disconnect(physicsClientId=self.client)
            self.client = -1

    def __enter__(self) -> "CameraRig":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class Box:
    """An axis-aligned box of the world: corners ``lo`` < ``hi`` (m) and colour (r, g, b, a in [0, 1])."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    rgba: tuple[float, float, float, float]

    @property
    def half_extents(self) -> list[float]:
        return [(h - l) / 2 for l, h in zip(self.lo, self.hi)]

    @property
    def center(self) -> list[float]:
        return [(h + l) / 2 for l, h in zip(self.lo, self.hi)]


def scene_boxes() -> tuple[Box, ...]:
    """What the rig paints instead of drawing: the table, the floor."""
    from sim.world.scene import TABLE_CENTER, TABLE_HALF_EXTENTS, TABLE_RGBA

    table = Box(tuple(c - h for c, h in zip(TABLE_CENTER, TABLE_HALF_EXTENTS)),
                tuple(c + h for c, h in zip(TABLE_CENTER, TABLE_HALF_EXTENTS)), TABLE_RGBA)
    floor = Box((-FLOOR_HALF, -FLOOR_HALF, FLOOR_Z - 0.02), (FLOOR_HALF, FLOOR_HALF, FLOOR_Z), FLOOR_RGBA)
    return table, floor


def face_colours(boxes: Sequence[Box]) -> tuple[np.ndarray, np.ndarray]:
    """(clear colour (3,), face colours (len(boxes), 6, 3)) as TinyRenderer draws them, uint8.

    Faces are numbered 2·axis + (0 for the low side, 1 for the high side): -x, +x, -y, +y, -z, +z. Each
    face is rendered once, alone, in a DIRECT client of its own, by a narrow camera looking at its centre."""
    import pybullet as pb

    c = pb.connect(pb.DIRECT)
    try:
        proj = pb.computeProjectionMatrixFOV(1.0, 1.0, 0.01, 10.0)
        clear = np.asarray(pb.getCameraImage(4, 4, pb.computeViewMatrix([0, 0, 1], [0, 0, 0], [0, 1, 0]), proj,
                                             renderer=pb.ER_TINY_RENDERER, shadow=0, physicsClientId=c)[2],
                           dtype=np.uint8).reshape(-1, 4)[0, :3]
        out = np.empty((len(boxes), 6, 3), np.uint8)
        for b, box in enumerate(boxes):
            shape = pb.createVisualShape(pb.GEOM_BOX, halfExtents=box.half_extents, rgbaColor=list(box.rgba),
                                         physicsClientId=c)
            body = pb.createMultiBody(0.0, -1, shape, basePosition=box.center, physicsClientId=c)
            for face in range(6):
                axis, high = divmod(face, 2)
                centre = np.asarray(box.center)
                centre[axis] = box.hi[axis] if high else box.lo[axis]
                eye = centre.copy()
                eye[axis] += 0.3 if high else -0.3
                up = [0.0, 0.0, 1.0] if axis != 2 else [1.0, 0.0, 0.0]
                rgba = pb.getCameraImage(4, 4, pb.computeViewMatrix(eye.tolist(), centre.tolist(), up), proj,
                                         renderer=pb.ER_TINY_RENDERER, shadow=0, physicsClientId=c)[2]
                out[b, face] = np.asarray(rgba, dtype=np.uint8).reshape(-1, 4)[5, :3]
            pb.removeBody(body, physicsClientId=c)
        return clear, out
    finally:
        pb.disconnect(physicsClientId=c)


def world_rays(rays: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The world components (dx, dy, dz) of optical-frame rays ``(N, 3)`` (z = 1) turned by ``rot``.

    Written out rather than ``rays @ rot.T``: that product goes to BLAS, whose threads would take both
    cores from the robot's tick for a 3x3 rotation."""
    x, y = rays[:, 0], rays[:, 1]
    r = rot.astype(np.float32)
    return tuple(r[i, 0] * x + r[i, 1] * y + r[i, 2] for i in range(3))   # type: ignore[return-value]


def nearest_faces(rays: Sequence[np.ndarray], eye: np.ndarray, boxes: Sequence[Box]) -> np.ndarray:
    """Per ray, ``6·box + face`` of the nearest face of ``boxes`` it meets, −1 where it meets none.

    ``rays`` are view directions in the world from ``eye``, by component (:func:`world_rays`). From
    outside a box only the faces towards the eye can be met first, at most one per axis: ray
    ``eye + t·d`` meets the plane of that face at ``t = (plane − eye[a]) / d[a]``, inside the face if its
    other two coordinates are within the box; the smallest such ``t > 0`` wins."""
    best = np.full(len(rays[0]), np.inf, np.float32)
    faces = np.full(len(rays[0]), -1, np.int32)
    with np.errstate(divide="ignore", invalid="ignore"):
        for b, box in enumerate(boxes):
            for axis in range(3):
                if eye[axis] < box.lo[axis]:
                    plane, face = box.lo[axis], 2 * axis
                elif eye[axis] > box.hi[axis]:
                    plane, face = box.hi[axis], 2 * axis + 1
                else:
                    continue                                    # the eye is between this axis's faces
                t = np.float32(plane - eye[axis]) / rays[axis]
                hit = (t > 0) & (t < best)
                for other in (axis + 1) % 3, (axis + 2) % 3:
                    x = t * rays[other] + np.float32(eye[other])
                    hit &= (x >= box.lo[other]) & (x <= box.hi[other])
                np.putmask(best, hit, t)
                np.putmask(faces, hit, 6 * b + face)
    return faces


def pixel_rays(cam: CameraSpec) -> np.ndarray:
    """(H·W, 3) direction of each pixel's ray in the optical frame (z forward), row-major like the image."""
    fx, fy, cx, cy = cam.intrinsics()
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    return np.stack([(u.ravel() - cx) / fx, (v.ravel() - cy) / fy, np.ones(u.size)], axis=1).astype(np.float32)


def project(cam: CameraSpec, eye: np.ndarray, rot: np.ndarray, point: Sequence[float]) -> tuple[float, float] | None:
    """Pixel (u, v) of world ``point`` in camera ``cam`` at pose (eye, rot), None behind the camera."""
    X, Y, Z = rot.T @ (np.asarray(point, dtype=float) - eye)
    if Z <= 0:
        return None
    fx, fy, cx, cy = cam.intrinsics()
    return fx * X / Z + cx, fy * Y / Z + cy


# ---------------------------------------------------------------- the camera process
def render_payloads(rig: CameraRig, cam: CameraSpec, t: float, rgb: np.ndarray) -> tuple[bytes, bytes, int]:
    """(image payload, calibration payload, JPEG bytes) of one rendered frame, as published."""
    import json

    from sim.bus.messages import camera_calibration, compressed_image

    jpeg = encode_jpeg(rgb)
    fx, fy, cx, cy = cam.intrinsics()
    calib = camera_calibration(t, cam.frame_id, cam.width, cam.height, fx, fy, cx, cy)
    return (compressed_image(t, cam.frame_id, jpeg), json.dumps(calib, separators=(",", ":")).encode(),
            len(jpeg))


def serve_renders(conn, cameras: list[CameraSpec], target: list[float] | None, background: bool = True) -> None:
    """The camera process's main: build a :class:`CameraRig`, then answer render requests until the
    pipe closes (the parent died or said ``None``).

    Request ``(req_id, t, q, names)`` -> reply ``(req_id, [(name, t, image, calibration, jpeg_bytes)],
    cpu_s)``; the first message sent is ``("ready", None, [], 0.0)``, or ``("error", text, [], 0.0)``.
    A ``background`` renderer (the live cameras beside a running robot) takes only CPU that nothing else
    wants (:func:`sim.process.take_only_idle_cpu`); a recorder's, with no tick to give way to, runs at
    full speed.
    SIGINT and SIGTERM are ignored (a terminal's Ctrl-C, or a kill of the process group, reaches it too:
    the parent decides, by closing the pipe; if the parent dies the pipe closes and so does this)."""
    import os
    import signal
    import time

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if background:          # loading the arm at nice 10, so that a busy machine does not starve the start
        try:
            os.nice(10)
        except OSError:
            pass
    try:
        rig = CameraRig(cameras, target)
    except Exception as e:  # told to the parent, which fails loudly with it
        conn.send(("error", f"{type(e).__name__}: {e}", [], 0.0))
        return
    if background:
        from sim.process import take_only_idle_cpu
        take_only_idle_cpu()
    by_name = {c.name: c for c in cameras}
    conn.send(("ready", None, [], 0.0))
    with rig:
        while True:
            try:
                req = conn.recv()
            except (EOFError, OSError):
                os._exit(0)          # nothing to flush: skip the interpreter's teardown (a second of it)
            if req is None:
                os._exit(0)
            req_id, t, q, names = req
            cpu0 = time.process_time()
            rig.pose_joints(q)
            out = []
            for name in names:
                cam = by_name[name]
                out.append((name, t, *render_payloads(rig, cam, t, rig.render_one(cam))))
            try:
                conn.send((req_id, out, time.process_time() - cpu0))
            except (BrokenPipeError, OSError):
                os._exit(0)
