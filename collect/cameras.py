"""Camera messages into a recording: the one place every recorder writes them.

Per camera NAME of robot ``panda`` a recording carries

    /panda/camera/NAME/image        foxglove.CompressedImage    the JPEG, stamped with the state's time
    /panda/camera/NAME/calibration  foxglove.CameraCalibration  with every image
    /tf                             foxglove.FrameTransforms    the camera's optical frame on its parent
                                                                (``world`` or ``panda_hand``), with every image

so Foxglove's Image panel shows the images and its 3D panel the camera. Payloads from zenoh are
untrusted: an image must decode as a ``foxglove.CompressedImage`` holding a JPEG/PNG (checked by its
magic bytes; never decoded as pixels here) and a calibration must be well-formed, else it is dropped
and counted; the bytes written are the payload as it arrived (what was published is what is recorded).
"""

from __future__ import annotations

from collections import Counter

from collect.mcap_io import RecordingWriter
from sim.bus.boundary import DropLog
from sim.bus.messages import (TF_TOPIC, CameraCalibration, CompressedImage, Keys, MessageError, frame_transform,
                              frame_transforms, topic)

IMAGE_SCHEMA = "foxglove.CompressedImage"
CALIBRATION_SCHEMA = "foxglove.CameraCalibration"
MAX_CAMERAS = 16            # distinct camera names a recording takes from outside


def camera_topics(keys: Keys, name: str) -> tuple[str, str]:
    return topic(keys.camera_image(name)), topic(keys.camera_calibration(name))


def camera_names(topics, keys: Keys) -> list[str]:
    """Names of the cameras whose image topic is among ``topics`` (sorted)."""
    out = set()
    for t in topics:
        hit = keys.camera_of(t)
        if hit is not None and hit[1] == "image":
            out.add(hit[0])
    return sorted(out)


class CameraWriter:
    """Writes camera payloads into ``writer`` (module doc); ``images`` counts them per camera."""

    def __init__(self, writer: RecordingWriter, keys: Keys, drops: DropLog | None = None):
        self.w, self.keys, self.drops = writer, keys, drops
        self.images: Counter = Counter()

    def _drop(self, reason: str, text: str) -> None:
        if self.drops is not None:
            self.drops.drop(reason, text)

    def sample(self, key: str, payload: bytes) -> bool:
        """An untrusted zenoh sample on a camera key: validated, then written at its own stamp."""
        hit = self.keys.camera_of(key)
        if hit is None:
            return False
        name, kind = hit
        if name not in self.images and len(self.images) >= MAX_CAMERAS:
            self._drop("malformed", f"{key}: more than {MAX_CAMERAS} cameras, ignored")
            return True
        try:
            if kind == "image":
                img = CompressedImage.decode(payload, key)
                self.image(name, img.t, payload)
            else:
                cal = CameraCalibration.decode(payload, key)
                self.calibration(name, cal.t, payload)
        except MessageError as e:
            self._drop("malformed", str(e))
        return True

    def image(self, name: str, t: float, payload: bytes) -> None:
        self.w.write(topic(self.keys.camera_image(name)), IMAGE_SCHEMA, payload, t)
        self.images[name] += 1

    def calibration(self, name: str, t: float, payload: bytes) -> None:
        """The calibration, and the camera's frame on ``/tf`` when it is one of our presets."""
        from sim.world.camera import PRESETS, camera_transform

        self.w.write(topic(self.keys.camera_calibration(name)), CALIBRATION_SCHEMA, payload, t)
        preset = PRESETS.get(name)
        if preset is not None:
            self.w.write(TF_TOPIC, "foxglove.FrameTransforms",
                         frame_transforms([frame_transform(t, *camera_transform(preset))]), t)

    def frame(self, name: str, t: float, image: bytes, calibration: bytes) -> None:
        """A frame rendered here (trusted payloads: :func:`sim.world.camera.render_payloads`)."""
        self.image(name, t, image)
        self.calibration(name, t, calibration)
