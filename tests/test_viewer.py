"""What a real viewer accepts from the live view (``sim run --foxglove``), checked with third-party parts only.

- every JSON schema the view advertises goes through **Foxglove Studio's own** JSON-schema parser
  (``parseJsonSchema`` of ``@foxglove/studio-base`` as published on npm, run by node: ``make test``
  fetches it), together with a message received on that channel: a schema it refuses makes the viewer
  drop the whole channel ("Failed to parse channel schema"), so nothing of it can be plotted;
- the Foxglove SDK's own log lines that a client can cause are throttled (5000 unknown channel ids
  in one ``subscribe`` must not write 5000 lines), and a client offering only the older subprotocol
  ``foxglove.websocket.v1`` is told why it is refused in the log.

The client is ``bench.foxglove_client`` (the ``websockets`` package and independent decoders).
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bench.foxglove_client import FoxgloveClient
from sim.bus.transport import free_port

ROOT = Path(__file__).resolve().parents[1]
PARSER_JS = ROOT / "tests" / "viewer" / "parse_schemas.js"


def _viewer_bundle() -> Path:
    """The chunk of Foxglove Studio's published build that holds its JSON-schema parser."""
    where = Path(os.environ.get("LFD_VIEWER_DIR", ROOT / ".venv" / "viewer"))
    for f in sorted(where.glob("package/assets/*.js")):
        if "function parseJsonSchema(" in f.read_text(errors="replace"):
            return f
    pytest.fail(f"Foxglove Studio's parser is not in {where}: run `make test` (it fetches @foxglove/studio-base "
                f"from npm into .venv/viewer)")


def foxglove_parse(cases: list[dict]) -> dict[str, dict]:
    """Foxglove's ``parseJsonSchema`` on each ``{"name", "schema", "sample"?}``: name -> {ok, error, types}."""
    node = shutil.which("node")
    if node is None:
        pytest.fail("node not found: install it (Debian: apt-get install -y nodejs); make test does")
    out = subprocess.run([node, str(PARSER_JS), str(_viewer_bundle())], input=json.dumps(cases),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return {r["name"]: r for r in map(json.loads, out.stdout.splitlines())}


def _sim(tmp_path: Path, *extra: str) -> tuple[subprocess.Popen, int]:
    port = free_port()
    p = subprocess.Popen([sys.executable, "-m", "sim.cli", "run", "--task", "reach", "--foxglove", f"127.0.0.1:{port}",
                          "--listen", f"tcp/127.0.0.1:{free_port()}", "--connect", f"tcp/127.0.0.1:{free_port()}",
                          *extra], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         env=dict(os.environ, PYTHONUNBUFFERED="1"))
    return p, port


async def _connect(port: int, timeout: float = 60.0) -> FoxgloveClient:
    t_end = time.monotonic() + timeout
    while True:
        try:
            return await FoxgloveClient.connect(f"ws://127.0.0.1:{port}")
        except OSError:
            if time.monotonic() > t_end:
                raise
            await asyncio.sleep(0.2)


def test_every_schema_the_live_view_advertises_parses_in_foxglove_with_its_messages(tmp_path):
    sim, port = _sim(tmp_path)

    async def session():
        c = await _connect(port)
        await c.wait_for_channels({"/panda/metrics", "/panda/state", "/panda/teleop/stats"})
        await c.subscribe()
        got = await c.receive(3.0)
        await c.close()
        return c, got

    try:
        c, got = asyncio.run(session())
    finally:
        sim.terminate()
        sim.communicate(timeout=30)
    json_channels = {ch["topic"]: ch for ch in c.channels.values() if ch["encoding"] == "json"}
    assert {"/panda/metrics", "/panda/state", "/panda/wrench/external", "/panda/policy/info",
            "/panda/teleop/stats"} <= set(json_channels)
    samples = {}
    for r in got:
        if r.topic in json_channels:
            samples.setdefault(r.topic, json.loads(r.data))
    cases = [{"name": ch["schemaName"], "schema": json.loads(ch["schema"]), **(
        {"sample": samples[topic]} if topic in samples else {})} for topic, ch in json_channels.items()]
    parsed = foxglove_parse(cases)
    refused = {n: r["error"] for n, r in parsed.items() if not r["ok"]}
    assert not refused, refused
    metrics = parsed["lfd.LiveMetrics"]["types"]["lfd.LiveMetrics"]
    assert {"speed:float64", "distance:float64", "lyapunov:float64"} <= set(metrics), metrics    # plottable
    assert "/panda/metrics" in samples and "distance" in samples["/panda/metrics"]    # and sent


def test_a_hostile_client_cannot_fill_the_log_and_an_old_subprotocol_is_told_why(tmp_path):
    sim, port = _sim(tmp_path)

    async def hostile():
        c = await _connect(port)
        await c.close()
        import websockets

        with pytest.raises(websockets.exceptions.InvalidStatus):           # the SDK speaks foxglove.sdk.v1 only
            async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.websocket.v1"]):
                pass
        for n in (3, 5000):        # 5000 makes the SDK drop the client (its queue fills): what it logs counts
            try:
                async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as ws:
                    await ws.recv()
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": i, "channelId": 900_000 + i} for i in range(n)]}))
                    for _ in range(300):
                        await ws.send(b"\x01\x07\x00\x00\x00garbage")       # data on a channel never advertised
                    await ws.send("{not json")
                    await asyncio.sleep(1.0)
            except websockets.exceptions.ConnectionClosed:
                pass

    try:
        asyncio.run(hostile())
        time.sleep(1.0)
    finally:
        sim.terminate()
        _, err = sim.communicate(timeout=30)
    lines = err.splitlines()
    about_clients = [ln for ln in lines if re.search(r"unknown channel|Invalid message|handshake", ln)]
    assert 0 < len(about_clients) <= 12, "\n".join(about_clients[:40])
    handshake = [ln for ln in lines if "handshake failed" in ln]
    assert handshake and "foxglove.sdk.v1 only" in handshake[0] and "foxglove.websocket.v1" in handshake[0], handshake
    assert len(lines) < 40, "\n".join(lines)


def _fetch_asset(c: FoxgloveClient, uri: str, request_id: int):
    """The Foxglove protocol's fetchAsset: a binary reply of opcode 0x04 (u32 request id, u8 status, u32
    error length, error, data)."""
    import struct

    async def go():
        await c.ws.send(json.dumps({"op": "fetchAsset", "uri": uri, "requestId": request_id}))
        while True:
            m = await asyncio.wait_for(c.ws.recv(), 30)
            if isinstance(m, bytes) and m[0] == 0x04 and struct.unpack_from("<I", m, 1)[0] == request_id:
                status, n = struct.unpack_from("<BI", m, 5)
                return status, m[10:10 + n].decode(), m[10 + n:]
    return go()


def _pybullet_mesh_bounds(obj: Path) -> np.ndarray:
    """(2, 3) bounds of an OBJ's vertices as PyBullet's own loader reads it (a concave triangle mesh)."""
    import pybullet as pb

    client = pb.connect(pb.DIRECT)
    try:
        shape = pb.createCollisionShape(pb.GEOM_MESH, fileName=str(obj), flags=pb.GEOM_FORCE_CONCAVE_TRIMESH,
                                        physicsClientId=client)
        body = pb.createMultiBody(0, shape, physicsClientId=client)
        return np.asarray(pb.getAABB(body, physicsClientId=client))      # a triangle mesh's: no margin
    finally:
        pb.disconnect(client)


def test_the_view_shows_the_pandas_own_meshes_and_its_urdf(tmp_path):
    """The scene's link entities name meshes the server hands out (fetchAsset), each a GLB whose vertices span
    what PyBullet itself loads from pybullet_data for that link; /robot_description is a URDF whose meshes are
    those same URIs; and the scene stays small (the meshes are fetched once, not streamed)."""
    import xml.etree.ElementTree as ET

    from sim.faces.meshes import panda_visuals

    sim, port = _sim(tmp_path)

    async def session():
        c = await _connect(port)
        await c.wait_for_channels({"/panda/scene", "/robot_description", "/tf"})
        await c.subscribe({"/panda/scene", "/robot_description", "/tf"})
        got = await c.receive(4.0)
        assets = {}
        for k, e in enumerate({e.models[0].url for r in got if r.topic == "/panda/scene"
                               for e in c.decode(r).entities if e.models}):
            assets[e] = await _fetch_asset(c, e, k + 1)
        missing = await _fetch_asset(c, "package://lfd_panda/meshes/nothing.glb", 999)
        await c.close()
        return c, got, assets, missing

    try:
        c, got, assets, missing = asyncio.run(session())
    finally:
        sim.terminate()
        sim.communicate(timeout=30)
    visuals = {lv.uri: lv for lv in panda_visuals()}
    assert set(assets) == set(visuals) and len(visuals) == 11
    assert missing[0] != 0                                              # an unknown URI is an error, not data
    for uri, (status, error, data) in assets.items():
        assert status == 0 and data[:4] == b"glTF", (uri, error)
        doc = json.loads(data[20:20 + int.from_bytes(data[12:16], "little")])
        lo = np.min([a["min"] for a in doc["accessors"] if "min" in a], axis=0)
        hi = np.max([a["max"] for a in doc["accessors"] if "max" in a], axis=0)
        gl = np.stack([[lo[0], -hi[2], lo[1]], [hi[0], -lo[2], hi[1]]])    # glTF +Y up back to the link's +Z up
        assert np.allclose(gl, _pybullet_mesh_bounds(visuals[uri].mesh), atol=1e-4), uri
    urdf = [json.loads(r.data)["data"] for r in got if r.topic == "/robot_description"]
    assert urdf, "no /robot_description"
    meshes = {m.get("filename") for m in ET.fromstring(urdf[0]).iter("mesh")}
    assert meshes == set(visuals)
    scene = [r for r in got if r.topic == "/panda/scene"]
    rate = sum(len(r.data) for r in scene) / 4.0
    assert rate < 60_000, f"the scene streams {rate:.0f} B/s"          # meshes by reference, a still arm's path


LAYOUT = ROOT / "config" / "foxglove" / "panda-live.json"
PANEL_TYPES = {"3D", "Image", "Teleop", "Plot", "Publish", "RosOut", "RawMessages"}   # Lichtblick's / Foxglove's ids
TELEOP_FIELDS = {f"{kind}-{axis}" for kind in ("linear", "angular") for axis in "xyz"}


def _panels(node) -> list[str]:
    return [node] if isinstance(node, str) else _panels(node["first"]) + _panels(node["second"])


def test_the_layout_file_opens_every_panel_on_what_the_view_serves(tmp_path):
    """config/foxglove/panda-live.json, the layout the view's first /log line names: a layout file as
    Lichtblick's importer checks it (configById, globalVariables, playbackConfig.speed, a panel tree whose every
    leaf is configured); 3D with the scene and /tf, frame labels off; Teleop on /cmd_vel moving along x and y;
    Plot of speed, distance and V(x) on fields Foxglove's own parser finds in the advertised schema; Publish
    presets that the view's decoders accept; Log and Raw Messages on advertised topics; Image on the scene
    camera's image and calibration, as a robot with ``--camera scene`` advertises them."""
    from sim.bus.messages import INPUT_MESSAGES, MessageError
    from sim.faces.foxglove import CMD_VEL_TOPIC, LAYOUT_FILE, greeting

    assert LAYOUT_FILE == LAYOUT and str(LAYOUT) in greeting("panda")
    layout = json.loads(LAYOUT.read_text())
    assert isinstance(layout["configById"], dict) and isinstance(layout["globalVariables"], dict)
    assert isinstance(layout["playbackConfig"]["speed"], (int, float)) and isinstance(layout["userNodes"], dict)
    leaves = _panels(layout["layout"])
    assert sorted(leaves) == sorted(layout["configById"]), "every panel in the tree is configured, and only those"
    kinds = {p.split("!")[0] for p in leaves}
    assert kinds == PANEL_TYPES, kinds
    cfg = layout["configById"]

    sim, port = _sim(tmp_path, "--camera", "scene:160x120@5")
    camera = {"/panda/camera/scene/image", "/panda/camera/scene/calibration"}

    async def advertised():
        c = await _connect(port)
        await c.wait_for_channels({"/panda/metrics", "/panda/scene", "/tf", "/log", "/panda/state"} | camera, timeout=60)
        await c.close()
        return {ch["topic"]: ch for ch in c.channels.values()}

    try:
        channels = asyncio.run(advertised())
    finally:
        sim.terminate()
        sim.communicate(timeout=30)

    three_d = cfg["3D!panda"]
    assert three_d["followTf"] == "world" and three_d["topics"]["/panda/scene"]["visible"]
    assert three_d["scene"]["transforms"]["showLabel"] is False and three_d["cameraState"]["distance"] < 5
    assert "/tf" in channels and "/panda/scene" in channels
    teleop = cfg["Teleop!cmdvel"]
    assert teleop["topic"] == CMD_VEL_TOPIC and teleop["publishRate"] >= 5
    buttons = {teleop[b]["field"] for b in ("upButton", "downButton", "leftButton", "rightButton")}
    assert buttons == {"linear-x", "linear-y"} and buttons <= TELEOP_FIELDS
    assert teleop["upButton"]["value"] > 0 > teleop["downButton"]["value"]

    plotted = {p["value"] for p in cfg["Plot!metrics"]["paths"] if p["enabled"]}
    ch = channels["/panda/metrics"]
    fields = foxglove_parse([{"name": ch["schemaName"], "schema": json.loads(ch["schema"])}])[ch["schemaName"]]
    known = {f"/panda/metrics.{f.split(':')[0]}" for f in fields["types"][ch["schemaName"]]}
    assert {"/panda/metrics.speed", "/panda/metrics.distance", "/panda/metrics.lyapunov"} <= plotted <= known

    presets = [c for k, c in cfg.items() if k.startswith("Publish!")]
    assert {json.loads(p["value"]).get("action") for p in presets} >= {"start", "stop", "discard"}
    for p in presets:
        assert p["topicName"] in ("/panda/episode/control", "/panda/push"), p
        value = json.loads(p["value"])
        if p["datatype"] == "lfd.EpisodeControl":
            INPUT_MESSAGES[p["datatype"]].decode(p["value"], p["topicName"])
        else:                                   # {} is the view's default push; any other must decode
            assert value == {} or INPUT_MESSAGES[p["datatype"]].decode(p["value"], p["topicName"])
    try:
        INPUT_MESSAGES["lfd.EpisodeControl"].decode('{"action": "explode"}', "x")
        raise AssertionError("a preset the view refuses would pass this check")
    except MessageError:
        pass
    assert cfg["RosOut!log"]["topicToRender"] == "/log" and cfg["RawMessages!state"]["topicPath"] in channels
    image = cfg["Image!scene"]["imageMode"]
    assert {image["imageTopic"], image["calibrationTopic"]} == camera
    assert channels[image["imageTopic"]]["schemaName"] == "foxglove.CompressedImage"
    assert channels[image["calibrationTopic"]]["schemaName"] == "foxglove.CameraCalibration"
