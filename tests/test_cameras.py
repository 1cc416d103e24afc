"""Cameras: the specs, the optics the presets state (a known point lands on the pixel the intrinsics and pose
predict), the camera process behind ``sim run --camera`` (images on zenoh, outside the tick's process,
restarted when killed), the live view's image channels read by a third-party Foxglove client, and
recordings whose images and calibrations validate under Foxglove's published schemas, read with
Foxglove's MCAP reader."""

from __future__ import annotations

import asyncio
import base64
import io
import json
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from PIL import Image

from sim.world.camera import (PRESETS, CameraRig, CameraSpecError, parse_camera_spec, parse_camera_specs, project,
                              quat_matrix)

READY_Q = [0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398]
SCHEMAS = Path(__file__).parent / "foxglove_schemas"


def test_camera_specs_parse_and_bad_ones_say_what_is_wrong_in_one_line():
    s = parse_camera_spec("scene:320x240@15")
    assert (s.name, s.width, s.height, s.rate, str(s)) == ("scene", 320, 240, 15.0, "scene:320x240@15")
    fx, fy, cx, cy = s.intrinsics()
    assert fx == fy and (cx, cy) == (159.5, 119.5)
    assert abs(fy - 120 / np.tan(np.radians(PRESETS["scene"].fov_y_deg) / 2)) < 1e-9
    for bad, why in [("cam:0x0@-1", "expected NAME:WIDTHxHEIGHT@HZ"), ("scene:0x0@5", "at least 64x48"),
                     ("scene:321x240@5", "even sizes"), ("scene:320x240@0", "rate 0 Hz"),
                     ("scene:320x240@61", "(0, 60]"), ("eye:320x240@5", "no preset 'eye'"),
                     ("scene:99999x99999@5", "at most")]:
        with pytest.raises(CameraSpecError, match=".*") as e:
            parse_camera_spec(bad)
        assert why in str(e.value) and "\n" not in str(e.value), (bad, str(e.value))
    with pytest.raises(CameraSpecError, match="given 2 times"):
        parse_camera_specs(["scene:64x48@5", "scene:128x96@5"])


def test_presets_are_optical_frames_with_the_stated_rotation():
    for p in PRESETS.values():
        R = quat_matrix(p.rotation)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) > 0.999
    # scene: z (forward) points from the camera to the workspace, y (image down) has a downward world part
    R = quat_matrix(PRESETS["scene"].rotation)
    assert R[2, 1] < 0 and np.dot(R[:, 2], np.subtract((0.36, 0.0, 0.33), PRESETS["scene"].translation)) > 0


def _marker_pixel(rgb: np.ndarray, uv: tuple[float, float]) -> np.ndarray:
    u, v = int(round(uv[0])), int(round(uv[1]))
    return rgb[v, u].astype(int)


def test_a_known_point_lands_where_the_intrinsics_and_pose_say_in_both_cameras():
    specs = parse_camera_specs(["scene:320x240@10", "wrist:256x192@10"])
    target = (0.52, -0.08, 0.21)
    with CameraRig(specs, target=target) as rig:
        rig.pose_joints(READY_Q)
        eye, rot = rig.camera_pose(specs[0])
        uv = project(specs[0], eye, rot, target)
        img = rig.render_one(specs[0])
        r, g, b = _marker_pixel(img, uv)
        assert r > 120 and g < 60 and b < 60, (uv, (r, g, b))          # the red target, at the predicted pixel
        weye, wrot = rig.camera_pose(specs[1])
    # a marker 25 cm in front of the wrist camera, off its axis
    point = weye + wrot @ np.array([0.04, -0.03, 0.25])
    with CameraRig(specs, target=point) as rig:
        img = rig.render(READY_Q)["wrist"]
        uv = project(specs[1], weye, wrot, point)
        fx, fy, cx, cy = specs[1].intrinsics()
        np.testing.assert_allclose(uv, (fx * 0.04 / 0.25 + cx, fy * -0.03 / 0.25 + cy))
        r, g, b = _marker_pixel(img, uv)
        assert r > 120 and g < 60 and b < 60, (uv, (r, g, b))
        # the hand frame: the wrist camera rides on panda_hand at the stated offset
        import pybullet as pb
        s = pb.getLinkState(rig.body, 8, computeForwardKinematics=1, physicsClientId=rig.client)
        np.testing.assert_allclose(weye, np.asarray(s[4]) + quat_matrix(s[5]) @ PRESETS["wrist"].translation,
                                   atol=1e-9)


def _free_port() -> int:
    from sim.bus.transport import free_port
    return free_port()


def test_sim_run_publishes_images_and_calibrations_from_a_process_of_their_own():
    from sim.bus.messages import CameraCalibration, CompressedImage, Keys
    from sim.bus.transport import ZenohOptions, open_session

    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "sim.cli", "run", "--task", "reach", "--listen",
                             f"tcp/127.0.0.1:{port}", "--camera", "scene:128x96@10", "--camera", "wrist:96x64@5",
                             "--duration", "6"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    got: queue.SimpleQueue = queue.SimpleQueue()
    keys = Keys()
    try:
        with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as s:
            sub = s.declare_subscriber(keys.cameras, lambda smp: got.put((str(smp.key_expr), smp.payload.to_bytes())))
            _, err = proc.communicate(timeout=120)
            sub.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, err[-2000:]
    msgs: dict[str, list] = {}
    while not got.empty():
        k, p = got.get()
        msgs.setdefault(k, []).append(p)
    for name, (w, h) in (("scene", (128, 96)), ("wrist", (96, 64))):
        images = [CompressedImage.decode(p, name) for p in msgs[keys.camera_image(name)]]
        cals = [CameraCalibration.decode(p, name) for p in msgs[keys.camera_calibration(name)]]
        assert len(images) >= 3 and len(cals) == len(images)
        assert {i.frame_id for i in images} == {f"{name}_camera"} and {c.frame_id for c in cals} == {f"{name}_camera"}
        rgb = np.asarray(Image.open(io.BytesIO(images[-1].data)))
        assert rgb.shape == (h, w, 3) and rgb.std() > 5                 # a picture, not a blank
        fx, fy, cx, cy = parse_camera_spec(f"{name}:{w}x{h}@5").intrinsics()
        np.testing.assert_allclose(cals[0].K, [fx, 0, cx, 0, fy, cy, 0, 0, 1])
        t = np.array([i.t for i in images])
        assert np.all(np.diff(t) > 0)                                   # stamped with the state's time:
        np.testing.assert_allclose(t * 1000, np.round(t * 1000), atol=1e-3)     # whole ticks of 1 ms
    summary = json.loads(err.strip().splitlines()[-1])
    assert summary["cameras"]["scene"]["images"] >= 3 and summary["cameras"]["wrist"]["jpeg_bytes"] > 0


def test_a_killed_camera_process_is_restarted_and_images_resume():
    from sim.bus.messages import Keys, RobotState
    from sim.bus.transport import ZenohOptions, open_session
    from sim.faces.camera import CameraFace

    keys = Keys("camkill")
    state = RobotState(t=0.0, seq=0, joint_names=[f"panda_joint{i}" for i in range(1, 8)], q=READY_Q, dq=[0.0] * 7,
                       tau=[0.0] * 7, ee_position=[0.3, 0, 0.5], ee_orientation=[1, 0, 0, 0],
                       ee_linear_velocity=[0, 0, 0], ee_angular_velocity=[0, 0, 0])
    images: queue.SimpleQueue = queue.SimpleQueue()
    with open_session(ZenohOptions(listen=[f"tcp/127.0.0.1:{_free_port()}"], connect=[])) as s:
        sub = s.declare_subscriber(keys.camera_image("scene"), lambda smp: images.put(1))
        face = CameraFace(s, keys, parse_camera_specs(["scene:64x48@20"]))
        stop = threading.Event()

        def feed():
            k = 0
            while not stop.wait(0.005):
                k += 1
                state.seq, state.t = k, k * 0.005
                face.on_tick(state, np.zeros(3))
        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        try:
            images.get(timeout=60)
            first = face.renderer.proc.pid
            face.renderer.proc.kill()
            t_end = time.monotonic() + 60
            while (face.renderer.proc is None or face.renderer.proc.pid == first) and time.monotonic() < t_end:
                time.sleep(0.05)
            while not images.empty():
                images.get()
            images.get(timeout=60)                       # images again, from the new process
            assert face.renderer.restarts == 1 and face.fatal is None
        finally:
            stop.set()
            feeder.join(5)
            face.close()
            sub.undeclare()
    assert face.renderer.proc is None


def test_the_live_view_shows_the_cameras_to_a_third_party_client():
    from bench.foxglove_client import FoxgloveClient
    from test_foxglove import _connect, sim_with_view

    topics = {"/panda/camera/scene/image", "/panda/camera/scene/calibration", "/panda/camera/wrist/image",
              "/panda/camera/wrist/calibration", "/tf"}

    async def watch(port, proc):
        c = await _connect(port, proc)
        got = []
        t_end = time.monotonic() + 90
        while not topics <= {ch["topic"] for ch in c.channels.values()} and time.monotonic() < t_end:
            got += await c.receive(0.2)                  # advertisements arrive as cameras first send
        await c.subscribe(topics)
        got = await c.receive(4.0)
        await c.close()
        return c, got

    with sim_with_view("--camera", "scene:128x96@10", "--camera", "wrist:96x64@10") as (port, proc):
        c, got = asyncio.run(watch(port, proc))
    by = {t: [c.decode(r) for r in got if r.topic == t] for t in topics}
    for name, shape in (("scene", (96, 128, 3)), ("wrist", (64, 96, 3))):
        ims = by[f"/panda/camera/{name}/image"]
        assert len(ims) >= 5 and c.channel_of(f"/panda/camera/{name}/image")["schemaName"] == "foxglove.CompressedImage"
        img = ims[-1]
        assert img.format == "jpeg" and img.frame_id == f"{name}_camera"
        assert np.asarray(Image.open(io.BytesIO(img.data))).shape == shape
        cal = by[f"/panda/camera/{name}/calibration"][-1]
        assert (cal.width, cal.height) == shape[1::-1] and cal.K[0] > 0 and cal.frame_id == f"{name}_camera"
    frames = {tr.child_frame_id: tr.parent_frame_id for m in by["/tf"] for tr in m.transforms}
    assert frames["scene_camera"] == "world" and frames["wrist_camera"] == "panda_hand"


def _published(name: str) -> jsonschema.protocols.Validator:
    schema = json.loads((SCHEMAS / f"{name}.json").read_text())
    cls = jsonschema.validators.validator_for(schema, default=jsonschema.Draft202012Validator)
    cls.check_schema(schema)
    return cls(schema, format_checker=cls.FORMAT_CHECKER)


def test_recorded_images_and_calibrations_validate_under_foxglove_schemas_with_foxglove_mcap_reader(tmp_path):
    from collect.record import record
    from test_schemas_foxglove import validate_recording

    out = tmp_path / "cams.mcap"
    record("reach", 2, out, seed=4, progress=False, cameras=parse_camera_specs(["scene:128x96@10", "wrist:96x64@5"]))
    validators = {"foxglove.CompressedImage": _published("CompressedImage"),
                  "foxglove.CameraCalibration": _published("CameraCalibration")}
    counts: dict[str, int] = {}
    invalid = 0
    camera_frames = set()
    with open(out, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            if schema.name in validators:
                payload = json.loads(message.data)
                errors = list(validators[schema.name].iter_errors(payload))
                invalid += len(errors)
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                if schema.name == "foxglove.CompressedImage":
                    Image.open(io.BytesIO(base64.b64decode(payload["data"]))).verify()     # a JPEG Pillow reads
                    assert payload["format"] == "jpeg"
            elif channel.topic == "/tf":
                camera_frames |= {t["child_frame_id"] for t in json.loads(message.data)["transforms"]
                                  if t["child_frame_id"].endswith("_camera")}
        summary = reader.get_summary()
    assert invalid == 0
    assert counts["/panda/camera/scene/image"] == counts["/panda/camera/scene/calibration"] > 10
    assert counts["/panda/camera/wrist/image"] > 5
    assert camera_frames == {"scene_camera", "wrist_camera"}
    assert summary.statistics.message_count == sum(validate_recording(out).values())   # every channel, ours too


def test_sim_run_with_cameras_ends_promptly_and_its_camera_process_with_it():
    """The robot's run ends (``--duration``) and the process is gone within 2 s, its camera process too.
    (Stopping by SIGINT/SIGTERM is the robot's own path, bounded by issue 17's signal handling: on main a
    signal landing in the tick's sub-millisecond queue wait can hang CPython 3.11 — seen here 1 in ~10 with
    cameras too, with the tick thread's stack in ``boundary.Inbox.get``; not a camera matter.)"""
    import re

    proc = subprocess.Popen([sys.executable, "-m", "sim.cli", "run", "--listen", f"tcp/127.0.0.1:{_free_port()}",
                             "--camera", "scene:64x48@10", "--camera", "wrist:64x48@10", "--duration", "3"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lines = []
    try:
        for line in proc.stderr:              # the summary is the last line, printed when the run has ended
            lines.append((time.monotonic(), line))
        proc.wait(30)
    finally:
        if proc.poll() is None:               # a failed run must not outlive the test
            proc.kill()
            proc.wait(10)
    child = int(re.search(r"rendering in process (\d+)", "".join(x for _, x in lines)).group(1))
    ended = lines[-1][0]
    summary = json.loads(lines[-1][1])
    assert proc.returncode == 0 and summary["ticks"] == 3000 and summary["cameras"]["wrist"]["images"] > 0
    assert time.monotonic() - ended < 2.0
    assert not os.path.exists(f"/proc/{child}") or "zombie" in open(f"/proc/{child}/status").read().lower()


def test_starting_the_camera_process_keeps_the_callers_signals_blocked():
    """A node blocks SIGINT/SIGTERM in every thread (sim.process.stop_on_signals); multiprocessing's start
    unblocks them in the calling thread (its resource tracker), which let a stop hang the tick's wait."""
    import signal

    from sim.faces.camera import RenderProcess

    seen: dict = {}

    def start_blocked():
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        proc = RenderProcess([parse_camera_spec("scene:64x48@5")])
        try:
            seen["mask"] = signal.pthread_sigmask(signal.SIG_BLOCK, ())
        finally:
            proc.kill()

    t = threading.Thread(target=start_blocked)
    t.start()
    t.join(120)
    assert {signal.SIGINT, signal.SIGTERM} <= seen["mask"], seen


def test_the_painted_table_and_floor_are_the_image_the_boxes_gave():
    """The rig paints the table and the floor instead of drawing them (TinyRenderer pays for every pixel
    a triangle covers, hidden ones too): with the two boxes drawn back, the image is the same but for
    pixels along the edges between painted faces, where the rasteriser's pixel centres and the rays differ
    by a fraction of a pixel. Poses include the wrist camera looking at the table's side and the floor."""
    import pybullet as pb

    from sim.world.camera import nearest_faces, world_rays

    def face_edges(rig: CameraRig, cam) -> np.ndarray:
        eye, rot = rig.camera_pose(cam)
        f = nearest_faces(world_rays(rig._rays[cam.name], rot), eye, rig.painted).reshape(cam.height, cam.width)
        e = np.zeros(f.shape, bool)
        for a, b in ((np.s_[:, 1:], np.s_[:, :-1]), (np.s_[1:, :], np.s_[:-1, :])):
            step = f[a] != f[b]
            e[a] |= step
            e[b] |= step
        return e

    rig = CameraRig([parse_camera_spec("scene:320x240@15"), parse_camera_spec("wrist:320x240@15")], [0.5, 0.1, 0.3])
    with rig:
        for q in ([0.0, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8], [0.3, 0.2, 0.0, -1.5, 0.0, 1.9, 0.8],
                  [-0.8, 0.5, 0.3, -1.2, 0.2, 1.2, 0.0], [1.2, 0.9, -0.5, -0.8, 0.5, 2.5, 1.5]):
            painted = rig.render(q)
            boxes = [pb.createMultiBody(0.0, -1, pb.createVisualShape(pb.GEOM_BOX, halfExtents=b.half_extents,
                                                                      rgbaColor=list(b.rgba), physicsClientId=rig.client),
                                        basePosition=b.center, physicsClientId=rig.client) for b in rig.painted]
            drawn = rig.render(q)
            for body in boxes:
                pb.removeBody(body, physicsClientId=rig.client)
            for cam in rig.cameras:
                differ = (painted[cam.name] != drawn[cam.name]).any(axis=2)
                off_edges = differ & ~face_edges(rig, cam)
                assert differ.mean() < 0.01, (cam.name, q, int(differ.sum()))
                assert off_edges.sum() <= 8, (cam.name, q, int(off_edges.sum()))
            # not vacuous: the table's top and the floor's fill a good part of the scene camera's image
            table_top, floor_top = rig._palette[1 + 5], rig._palette[1 + 6 + 5]
            scene = painted["scene"]
            packed = np.dstack([scene, np.full(scene.shape[:2], 255, np.uint8)]).view(np.uint32)[:, :, 0]
            assert (packed == table_top).mean() > 0.2 and (packed == floor_top).mean() > 0.1

def test_the_live_camera_process_takes_only_idle_cpu_and_a_recorders_runs_at_full_speed():
    """Beside a running robot the renderer is in SCHED_IDLE: a niced renderer woke with the scheduler's
    credit for its sleep and held the core through the first milliseconds of every render, where most
    late ticks fell (bench/results/experiments.md). A recorder's renderer has no tick to give way to."""
    import os

    from sim.faces.camera import RenderProcess

    live = RenderProcess([parse_camera_spec("scene:64x48@5")])
    recorder = RenderProcess([parse_camera_spec("scene:64x48@5")], background=False)
    try:
        assert os.sched_getscheduler(live.proc.pid) == os.SCHED_IDLE
        assert os.sched_getscheduler(recorder.proc.pid) == os.SCHED_OTHER
        assert os.getpriority(os.PRIO_PROCESS, recorder.proc.pid) == os.getpriority(os.PRIO_PROCESS, 0)
        live.request(1, 0.5, READY_Q, ["scene"])            # and the idle-class process still renders
        reply = live.reply(30.0)
        assert reply is not None and reply[0] == 1 and reply[1][0][0] == "scene"
    finally:
        live.kill()
        recorder.kill()


def test_a_stopped_camera_process_counts_as_hung_and_a_rendering_one_as_working():
    """The scheduler waits past its reply timeout only for a renderer that is starved (runnable, or
    using CPU), never for one that makes no progress (here: stopped with SIGSTOP)."""
    import os
    import signal
    import time

    from sim.faces.camera import RenderProcess

    proc = RenderProcess([parse_camera_spec("scene:320x240@5")])
    try:
        os.kill(proc.proc.pid, signal.SIGSTOP)
        proc.request(1, 0.5, READY_Q, ["scene"])
        time.sleep(0.2)
        assert not proc.working()
        assert proc.reply(0.2) is None
        os.kill(proc.proc.pid, signal.SIGCONT)
        reply = proc.reply(30.0)
        assert reply is not None and reply[0] == 1
        busy = False                            # renders back to back: caught runnable or having used CPU
        for k in range(2, 40):
            proc.request(k, 0.5, READY_Q, ["scene"])
            time.sleep(0.002)
            busy = busy or proc.working()
            assert proc.reply(30.0)[0] == k
        assert busy
    finally:
        os.kill(proc.proc.pid, signal.SIGCONT)
        proc.kill()
