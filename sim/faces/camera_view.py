"""The cameras in the Foxglove live view: a hook the view (:mod:`sim.faces.foxglove`) calls each frame.

Whatever publishes on ``<robot>/camera/NAME/{image,calibration}`` (``sim run --camera``, a camera of
another process) is shown on Foxglove channels of the same names:

    /panda/camera/NAME/image        foxglove.CompressedImage     the Image panel (choose the topic)
    /panda/camera/NAME/calibration  foxglove.CameraCalibration   the Image panel's calibration; the 3D panel
                                                                 draws the camera's frustum in its frame
    /tf                             the camera's optical frame (``world -> scene_camera``,
                                    ``panda_hand -> wrist_camera``), with each calibration

The zenoh callback keeps only the newest sample per key (a dict assignment, no decoding); the view thread
takes them at its rate, decodes them through :mod:`sim.bus.messages` (size-capped; an image must hold a
JPEG/PNG) and logs them — so a camera faster than the view never queues, and a malformed sample is
counted and dropped like any other input. At most ``MAX_CAMERAS`` names are followed.
"""

from __future__ import annotations

import time
from typing import Any

from sim.bus.boundary import DropLog
from sim.bus.messages import MAX_IMAGE_BYTES, CameraCalibration, CompressedImage, Keys, MessageError, stamp, topic

MAX_CAMERAS = 16


class CameraChannels:
    """Camera channels of one live view (module doc); ``publish()`` from the view thread, ``close()`` at the end."""

    def __init__(self, session: Any, keys: Keys, ctx: Any, tf_channel: Any, drops: DropLog):
        self.keys, self.ctx, self.tf, self.drops = keys, ctx, tf_channel, drops
        self._newest: dict[str, Any] = {}
        self._channels: dict[str, tuple[Any, Any]] = {}
        self.images = 0

        def keep(sample) -> None:
            key = str(sample.key_expr)
            if len(sample.payload) <= MAX_IMAGE_BYTES and (key in self._newest or len(self._newest) < 4 * MAX_CAMERAS):
                self._newest[key] = sample
        self._sub = session.declare_subscriber(keys.cameras, keep)

    def _channels_of(self, name: str):
        from foxglove.channels import CameraCalibrationChannel, CompressedImageChannel

        if name not in self._channels:
            if len(self._channels) >= MAX_CAMERAS:
                return None
            self._channels[name] = (CompressedImageChannel(topic(self.keys.camera_image(name)), context=self.ctx),
                                    CameraCalibrationChannel(topic(self.keys.camera_calibration(name)),
                                                             context=self.ctx))
        return self._channels[name]

    def publish(self) -> None:
        """Log the newest image and calibration of every camera that sent one since the last call."""
        from foxglove.messages import (CameraCalibration as FxCalibration, CompressedImage as FxImage,
                                       FrameTransform, FrameTransforms, Quaternion, Timestamp, Vector3)

        from sim.world.camera import PRESETS, camera_transform

        for key in list(self._newest):
            sample = self._newest.pop(key, None)
            hit = self.keys.camera_of(key)
            if sample is None or hit is None:
                continue
            name, kind = hit
            channels = self._channels_of(name)
            if channels is None:
                self.drops.drop("channels", f"{key}: more than {MAX_CAMERAS} cameras")
                continue
            now = time.time_ns()
            try:
                if kind == "image":
                    img = CompressedImage.decode(sample.payload.to_bytes(), key)
                    if channels[0].has_sinks():
                        channels[0].log(FxImage(timestamp=_ts(Timestamp, img.t), frame_id=img.frame_id,
                                                data=img.data, format=img.format), log_time=now)
                    self.images += 1
                    continue
                cal = CameraCalibration.decode(sample.payload.to_bytes(), key)
            except MessageError as e:
                self.drops.drop("malformed", str(e))
                continue
            fx, _, cx, _, fy, cy = cal.K[:6]
            channels[1].log(FxCalibration(
                timestamp=_ts(Timestamp, cal.t), frame_id=cal.frame_id, width=cal.width, height=cal.height,
                distortion_model="plumb_bob", D=[0.0] * 5, K=cal.K, R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                P=[fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]), log_time=now)
            preset = PRESETS.get(name)
            if preset is not None and self.tf.has_sinks():
                parent, child, t, r = camera_transform(preset)
                self.tf.log(FrameTransforms(transforms=[FrameTransform(
                    timestamp=_ts(Timestamp, cal.t), parent_frame_id=parent, child_frame_id=child,
                    translation=Vector3(x=t[0], y=t[1], z=t[2]),
                    rotation=Quaternion(x=r[0], y=r[1], z=r[2], w=r[3]))]), log_time=now)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass


def _ts(cls, t: float):
    s = stamp(t)
    return cls(s["sec"], s["nsec"])
