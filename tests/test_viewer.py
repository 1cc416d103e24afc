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
