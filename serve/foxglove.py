"""``serve start --foxglove [HOST:]PORT``: the live view of a served run, with what the model knows.

The view (:class:`sim.faces.foxglove.LiveView`) follows the robot over zenoh (``<robot>/state``,
``<robot>/wrench/external``: newest-only, decoded at the view's rate) and draws, besides the arm,
the served model's target or learned limit cycle; ``/panda/metrics`` carries V(x) of the model
being served (read at each frame, so a model swap shows at once) and the distance to the target or
cycle; ``/panda/policy/info`` is the node's own info. Teleoperation from Foxglove works here too
(its commands compete with the policy's; the robot warns about the second source).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from sim.bus.limits import VelocityLimits
from sim.faces.foxglove import FoxgloveSettings, LiveView, Overlay

def cycle_in_world(motion: Any) -> np.ndarray:
    """The learned limit cycle of periodic ``motion`` (N, 3) in world coordinates."""
    from learn.fitting import learned_cycle

    z, _ = learned_cycle(motion, 400)
    return motion.frame.to_world(z) if motion.frame is not None else z


def model_overlay(node: Any) -> Overlay:
    """Target, learned cycle and V(x) of the model ``node`` serves (``node.model`` read each call)."""
    motion = node.model
    periodic = getattr(motion, "kind", "") == "periodic"

    def lyapunov(x: np.ndarray) -> float:
        return float(np.asarray(node.model.lyapunov(x)).reshape(-1)[0])

    return Overlay(target=np.asarray(motion.target, dtype=float).reshape(-1)[:3],
                   path=cycle_in_world(motion) if periodic else None, path_label="learned cycle",
                   periodic=periodic, lyapunov=lyapunov, info=node.info)


def policy_face(endpoint: tuple[str, int], limits: VelocityLimits) -> Callable[[Any, Any], LiveView]:
    """A face for :func:`serve.policy.run`: the live view of the robot this policy serves."""
    def make(session, node) -> LiveView:
        view = LiveView(session, node.keys, FoxgloveSettings(host=endpoint[0], port=endpoint[1], limits=limits),
                        model_overlay(node))
        view.follow()
        return view
    return make
