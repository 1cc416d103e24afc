"""The simulated world: Z up, gravity, a table, a Franka Panda on a fixed base, physics at 1 kHz.

Each :class:`World` owns its own PyBullet client (never the global default one), so several
worlds can live in one process (tests, benchmarks). DIRECT mode (headless, deterministic for
identical commands) is the default; ``gui=True`` opens PyBullet's window to watch, or to drag the
arm with the left mouse button while a teaching controller runs (ctrl + mouse moves the camera). In the GUI the world
paces itself to the wall clock unless ``realtime=False``.

Frame: the robot base (``panda_link0``) is at the world origin on the table top (z = 0), the
table extends in front of the robot along +x.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Callable, Sequence

import numpy as np
import pybullet as pb
import pybullet_data

from sim.world.panda import Panda

GRAVITY = 9.81
TABLE_HALF_EXTENTS = (0.7, 0.8, 0.025)    # m; top surface at z = 0
TABLE_CENTER = (0.4, 0.0, -0.025)
TABLE_RGBA = (0.62, 0.5, 0.38, 1.0)
# the GUI's camera (distance m, yaw deg, pitch deg, target): the workspace in front of the robot, where
# the tasks' targets and paths are, and the table's near half
GUI_CAMERA = (1.15, 50.0, -32.0, (0.45, 0.0, 0.18))


class World:
    """One PyBullet physics client with a table and a Panda (``world.panda``)."""

    def __init__(self, gui: bool = False, dt: float = 1e-3, seed: int = 0, realtime: bool | None = None):
        if not dt > 0:
            raise ValueError(f"time step must be positive, got {dt}")
        self.gui = gui
        self.dt = float(dt)
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.realtime = gui if realtime is None else realtime
        if gui and sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
            # PyBullet's GUI would print "cannot connect to X server" and exit the whole process
            raise RuntimeError("the PyBullet GUI needs a display (DISPLAY is not set): run without --gui")
        self.client = pb.connect(pb.GUI if gui else pb.DIRECT)
        if self.client < 0:
            raise RuntimeError("could not start PyBullet (only one GUI window per process is possible)")
        c = self.client
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        pb.setGravity(0.0, 0.0, -GRAVITY, physicsClientId=c)
        pb.setTimeStep(self.dt, physicsClientId=c)
        pb.setPhysicsEngineParameter(numSubSteps=0, deterministicOverlappingPairs=1, physicsClientId=c)
        if gui:
            pb.configureDebugVisualizer(pb.COV_ENABLE_GUI, 0, physicsClientId=c)
            # shadows cost the most frames with a software renderer (Xvfb, VMs), and frames cost ticks
            pb.configureDebugVisualizer(pb.COV_ENABLE_SHADOWS, 0, physicsClientId=c)
            # the workspace in front of the robot: the tasks' targets and paths, the table's near half
            pb.resetDebugVisualizerCamera(*GUI_CAMERA, physicsClientId=c)
        self.floor = pb.loadURDF("plane.urdf", [0.0, 0.0, -0.75], physicsClientId=c)
        self.table = pb.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=pb.createCollisionShape(pb.GEOM_BOX, halfExtents=TABLE_HALF_EXTENTS,
                                                            physicsClientId=c),
            baseVisualShapeIndex=pb.createVisualShape(pb.GEOM_BOX, halfExtents=TABLE_HALF_EXTENTS,
                                                      rgbaColor=list(TABLE_RGBA), physicsClientId=c),
            basePosition=TABLE_CENTER, physicsClientId=c)
        self.t = 0.0
        self.steps = 0
        self.panda = Panda(c, clock=lambda: self.t)
        self._markers: dict[str, int] = {}
        self._wall0: float | None = None

    # ------------------------------------------------------------ time
    def step(self, n: int = 1) -> None:
        """Advance physics by ``n`` steps of ``dt`` (forces from ``apply_external_force`` act for one)."""
        for _ in range(n):
            pb.stepSimulation(physicsClientId=self.client)
            self.steps += 1
            self.t = self.steps * self.dt      # no float drift over long runs
        if self.realtime:
            now = time.perf_counter()
            if self._wall0 is None:
                self._wall0 = now - self.t
            ahead = self.t - (now - self._wall0)
            if ahead > 0:
                time.sleep(ahead)

    # ------------------------------------------------------------ visuals (no collision, no effect on physics)
    def set_marker(self, name: str, position: Sequence[float], radius: float = 0.012,
                   rgba: Sequence[float] = (0.9, 0.2, 0.2, 0.8)) -> None:
        """Show (or move) a sphere named ``name``, e.g. the target or the teacher's hand."""
        pos = [float(x) for x in position]
        if name not in self._markers:
            vis = pb.createVisualShape(pb.GEOM_SPHERE, radius=radius, rgbaColor=list(rgba),
                                       physicsClientId=self.client)
            self._markers[name] = pb.createMultiBody(baseMass=0.0, baseVisualShapeIndex=vis,
                                                     basePosition=pos, physicsClientId=self.client)
        else:
            pb.resetBasePositionAndOrientation(self._markers[name], pos, [0, 0, 0, 1],
                                               physicsClientId=self.client)

    def screen_point(self, position: Sequence[float]) -> tuple[int, int] | None:
        """Pixel (column, row from the top left) of world point ``position`` in the GUI window's view, or
        None outside it (DIRECT mode: None). Where a person (or a test's mouse) finds the arm."""
        if not self.gui:
            return None
        dist, yaw, pitch, target = GUI_CAMERA
        want = np.asarray(pb.computeViewMatrixFromYawPitchRoll(target, dist, yaw, pitch, 0.0, 2), dtype=float)
        t_end = time.monotonic() + 10.0
        while True:   # the GUI's own thread sets the window and the camera up: just after start, not yet
            w, h, view, proj = pb.getDebugVisualizerCamera(physicsClientId=self.client)[:4]
            ready = w > 0 and h > 0 and np.allclose(view, want, atol=1e-4) and proj[11] != 0
            if ready or time.monotonic() > t_end:
                break
            time.sleep(0.05)
        V = np.asarray(view, dtype=float).reshape(4, 4).T          # PyBullet's matrices are column-major
        P = np.asarray(proj, dtype=float).reshape(4, 4).T
        clip = P @ V @ np.append(np.asarray(position, dtype=float), 1.0)
        if clip[3] <= 0:
            return None
        ndc = clip[:3] / clip[3]
        if not (-1 <= ndc[0] <= 1 and -1 <= ndc[1] <= 1):
            return None
        return int(round((ndc[0] + 1) / 2 * w)), int(round((1 - ndc[1]) / 2 * h))

    def draw_path(self, points: np.ndarray, rgb: Sequence[float] = (0.1, 0.4, 0.9), width: float = 2.0) -> None:
        """Draw a path (N, 3) in the GUI as dots about 3 mm apart (debug items exist only in the GUI).

        One ``addUserDebugPoints`` call: a debug *line* per segment costs a round trip to the GUI
        each (tens of ms with a software renderer: 400 segments took 20 s under Xvfb)."""
        if not self.gui:
            return
        pts = np.asarray(points, dtype=float)
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        n = int(min(2000, max(2, s[-1] / 0.003)))
        at = np.linspace(0.0, s[-1], n)
        dots = np.column_stack([np.interp(at, s, pts[:, k]) for k in range(3)])
        pb.addUserDebugPoints(dots.tolist(), [list(rgb)] * n, pointSize=max(1.0, 1.5 * width),
                              physicsClientId=self.client)

    def add_surface(self, origin: Sequence[float], axes: np.ndarray, height: Callable[[np.ndarray, np.ndarray], np.ndarray],
                    half_size: float = 0.2, n: int = 25, rgba: Sequence[float] = (0.95, 0.75, 0.65, 1.0)) -> int:
        """A visual-only curved surface ``origin + u a0 + v a1 + height(u, v) a2`` (e.g. a back to massage).

        ``axes`` (3, 3) orthonormal columns; the surface is a grid mesh of ``n`` x ``n`` vertices over
        ``|u|, |v| <= half_size``. It has no collision shape: the arm moves over it, never hits it.
        """
        ax = np.asarray(axes, dtype=float)
        u, v = np.meshgrid(np.linspace(-half_size, half_size, n), np.linspace(-half_size, half_size, n))
        h = np.asarray(height(u, v), dtype=float)
        verts = (np.asarray(origin, dtype=float) + u[..., None] * ax[:, 0] + v[..., None] * ax[:, 1]
                 + h[..., None] * ax[:, 2]).reshape(-1, 3)
        idx = []
        for i in range(n - 1):
            for j in range(n - 1):
                a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
                idx += [a, b, d, a, d, c, a, d, b, a, c, d]   # both sides visible
        vis = pb.createVisualShape(pb.GEOM_MESH, vertices=verts.tolist(), indices=idx, rgbaColor=list(rgba),
                                   physicsClientId=self.client)
        return pb.createMultiBody(baseMass=0.0, baseVisualShapeIndex=vis, physicsClientId=self.client)

    # ------------------------------------------------------------ lifetime
    def close(self) -> None:
        if self.client >= 0:
            try:
                pb.disconnect(physicsClientId=self.client)
            finally:
                self.client = -1

    def __enter__(self) -> "World":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # a forgotten world must not leak a physics server
        try:
            self.close()
        except Exception:
            pass
