"""``serve router``: a zenoh router for several processes or hosts.

No registry here ships ``zenohd``; a Python session in router mode routes the same protocol. By
default it listens on ``tcp/127.0.0.1:7447`` only — where every node looks when given no
``--connect`` (see :mod:`sim.bus.transport`). ``--listen tcp/0.0.0.0:7447`` opens it to the network
(pair that with a ``--config`` carrying TLS / access control).
"""

from __future__ import annotations

import json
import logging
import threading

from sim.bus.transport import ZenohOptions, open_session, zenoh_config

log = logging.getLogger("serve.router")


def run_router(opts: ZenohOptions, stop: threading.Event) -> None:
    """Route until ``stop`` is set; logs the locators it listens on."""
    if opts.mode != "router":
        opts = ZenohOptions(mode="router", listen=opts.listen, connect=opts.connect, config_file=opts.config_file)
    listen = json.loads(zenoh_config(opts).get_json("listen/endpoints"))
    with open_session(opts) as session:
        log.info("zenoh router %s up, listening on %s", session.info.zid(), ", ".join(listen))
        while not stop.wait(0.5):
            pass
