"""The Panda's own meshes for viewers: PyBullet's ``franka_panda`` visual meshes (``pybullet_data``, OBJ with a
colour texture) converted to binary glTF (GLB), which Foxglove's ``ModelPrimitive`` and URDF layer load.

What is converted is exactly what PyBullet loads for each link (the ``<visual>`` mesh of ``panda.urdf``
and its origin), once per machine (a disk cache, :class:`PandaAssets`); a viewer fetches each link's file
once per connection (the WebSocket ``fetchAsset`` request, by ``package://`` URI) and caches it, so the
scene itself only names them: 4.4 MB once, then ~1.3 kB/s of scene entities.

Conversion (:func:`obj_to_glb`): OBJ faces are fanned into triangles; each face takes the colour of its
material (``Kd``), or — where the material has a texture (``map_Kd colors.png``: a palette of flat
colours) — the texture's colour at the face's mean UV; faces are grouped by colour (rounded to 1/32)
into one glTF primitive each, with flat vertex normals from the OBJ's ``vn`` (or the face normal).
glTF is +Y up and viewers turn it to +Z up, so a point (x, y, z) of the link frame is stored as
(x, z, -y). Nothing here runs in the robot's tick.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import threading
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PACKAGE = "lfd_panda"                 # package://lfd_panda/... : the URIs the viewer asks the face for
URDF_NAME = "franka_panda/panda.urdf"  # in pybullet_data
WHITE = (1.0, 1.0, 1.0)
COLOUR_STEP = 1.0 / 32                # colours closer than this share a primitive


@dataclass(frozen=True)
class LinkVisual:
    link: str                          # URDF link name (a /tf frame)
    mesh: Path                         # the OBJ PyBullet loads
    xyz: tuple[float, float, float]    # visual origin in the link frame
    rpy: tuple[float, float, float]
    uri: str                           # package://lfd_panda/meshes/<link>.glb


def _data_path() -> Path:
    import pybullet_data
    return Path(pybullet_data.getDataPath())


def panda_visuals() -> list[LinkVisual]:
    """Every link of ``panda.urdf`` that has a visual mesh, as the URDF states it."""
    urdf = _data_path() / URDF_NAME
    root = ET.parse(urdf).getroot()
    out = []
    for link in root.iter("link"):
        visual = link.find("visual")
        mesh = visual.find("geometry/mesh") if visual is not None else None
        if mesh is None:
            continue
        origin = visual.find("origin")
        xyz = tuple(float(v) for v in (origin.get("xyz", "0 0 0") if origin is not None else "0 0 0").split())
        rpy = tuple(float(v) for v in (origin.get("rpy", "0 0 0") if origin is not None else "0 0 0").split())
        rel = mesh.get("filename").replace("package://", "")
        name = link.get("name")
        out.append(LinkVisual(name, urdf.parent / rel, xyz, rpy, f"package://{PACKAGE}/meshes/{name}.glb"))
    return out


def robot_description() -> str:
    """``panda.urdf`` with every mesh pointing at its GLB (``package://lfd_panda/meshes/<link>.glb``), for
    ``/robot_description``: a viewer's URDF layer then draws the same meshes, fetched from the face."""
    urdf = _data_path() / URDF_NAME
    tree = ET.parse(urdf)
    for link in tree.getroot().iter("link"):
        for tag in ("visual", "collision"):
            for mesh in link.findall(f"{tag}/geometry/mesh"):
                mesh.set("filename", f"package://{PACKAGE}/meshes/{link.get('name')}.glb")
    return ET.tostring(tree.getroot(), encoding="unicode")


# ---------------------------------------------------------------- OBJ -> GLB
def _read_mtl(path: Path) -> dict[str, tuple[tuple[float, float, float], np.ndarray | None]]:
    """material name -> (Kd, texture as an (H, W, 3) float array or None)."""
    out: dict[str, tuple[tuple[float, float, float], np.ndarray | None]] = {}
    if not path.is_file():
        return out
    name, kd, tex = None, WHITE, None
    for line in path.read_text(errors="replace").splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "newmtl":
            if name is not None:
                out[name] = (kd, tex)
            name, kd, tex = " ".join(parts[1:]), WHITE, None
        elif parts[0] == "Kd" and len(parts) >= 4:
            kd = (float(parts[1]), float(parts[2]), float(parts[3]))
        elif parts[0] == "map_Kd" and len(parts) >= 2:
            img = path.parent / parts[-1]
            if img.is_file():
                import matplotlib.image as mpimg
                tex = np.asarray(mpimg.imread(str(img)), dtype=float)[..., :3]
    if name is not None:
        out[name] = (kd, tex)
    return out


def obj_to_glb(path: Path) -> bytes:
    """One OBJ file as a GLB (see the module doc)."""
    v, vt, vn = [], [], []
    corners: list[tuple[int, int, int]] = []          # (v, vt, vn), 0-based, -1: none
    face_material: list[str] = []
    materials: dict = {}
    current = ""
    for line in path.read_text(errors="replace").splitlines():
        if not line or line[0] == "#":
            continue
        parts = line.split()
        tag = parts[0]
        if tag == "v":
            v.append((float(parts[1]), float(parts[2]), float(parts[3])))
        elif tag == "vt":
            vt.append((float(parts[1]), float(parts[2]) if len(parts) > 2 else 0.0))
        elif tag == "vn":
            vn.append((float(parts[1]), float(parts[2]), float(parts[3])))
        elif tag == "f":
            refs = []
            for token in parts[1:]:
                fields = (token.split("/") + ["", ""])[:3]
                idx = []
                for f, n in zip(fields, (len(v), len(vt), len(vn))):
                    i = int(f) if f else 0
                    idx.append(i - 1 if i > 0 else (n + i if i < 0 else -1))
                refs.append(tuple(idx))
            for k in range(1, len(refs) - 1):       # a polygon as a fan of triangles
                corners.extend((refs[0], refs[k], refs[k + 1]))
                face_material.append(current)
        elif tag == "usemtl":
            current = " ".join(parts[1:])
        elif tag == "mtllib":
            materials.update(_read_mtl(path.parent / " ".join(parts[1:])))
    P = np.asarray(v, dtype=np.float64)
    C = np.asarray(corners, dtype=np.int64).reshape(-1, 3, 3)             # (faces, corner, v/vt/vn)
    colours = _face_colours(C, face_material, materials, np.asarray(vt, dtype=np.float64).reshape(-1, 2))
    N = np.asarray(vn, dtype=np.float64).reshape(-1, 3)
    tri = P[C[:, :, 0]]                                                   # (faces, 3, 3)
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    face_n /= np.maximum(np.linalg.norm(face_n, axis=1, keepdims=True), 1e-12)
    normals = np.where((C[:, :, 2:3] >= 0), N[np.clip(C[:, :, 2], 0, None)] if len(N) else 0.0, face_n[:, None, :])
    prims = []
    keys = np.round(colours / COLOUR_STEP).astype(np.int64)
    for key in np.unique(keys, axis=0):
        sel = np.all(keys == key, axis=1)
        pos = tri[sel].reshape(-1, 3)
        nrm = normals[sel].reshape(-1, 3)
        both = np.round(np.hstack([pos, nrm]), 6)
        unique, inverse = np.unique(both, axis=0, return_inverse=True)
        prims.append((unique[:, :3], unique[:, 3:], inverse.reshape(-1).astype(np.uint32),
                      tuple(float(c) for c in colours[sel].mean(axis=0))))
    return _glb(prims)


def _face_colours(C: np.ndarray, face_material: list[str], materials: dict, VT: np.ndarray) -> np.ndarray:
    out = np.empty((len(C), 3))
    mats = np.asarray(face_material)
    for name in set(face_material):
        sel = mats == name
        kd, tex = materials.get(name, (WHITE, None))
        if tex is None or not len(VT):
            out[sel] = kd
            continue
        uv = VT[np.clip(C[sel][:, :, 1], 0, None)].mean(axis=1)           # the face's mean UV
        h, w = tex.shape[:2]
        col = np.clip((uv[:, 0] % 1.0) * w, 0, w - 1).astype(int)
        row = np.clip((1.0 - uv[:, 1] % 1.0) * h, 0, h - 1).astype(int)   # OBJ v runs up, images down
        out[sel] = tex[row, col] * np.asarray(kd)
    return out


def _glb(prims: list[tuple[np.ndarray, np.ndarray, np.ndarray, tuple]]) -> bytes:
    """A GLB of one mesh with a primitive per (positions, normals, indices, colour); Z-up -> glTF Y-up."""
    binary = bytearray()
    views, accessors, primitives, materials = [], [], [], []

    def add(data: bytes, target: int) -> int:
        while len(binary) % 4:
            binary.append(0)
        views.append({"buffer": 0, "byteOffset": len(binary), "byteLength": len(data), "target": target})
        binary.extend(data)
        return len(views) - 1

    for pos, nrm, idx, colour in prims:
        gp = np.column_stack([pos[:, 0], pos[:, 2], -pos[:, 1]]).astype(np.float32)
        gn = np.column_stack([nrm[:, 0], nrm[:, 2], -nrm[:, 1]]).astype(np.float32)
        a_pos = len(accessors)
        accessors.append({"bufferView": add(gp.tobytes(), 34962), "componentType": 5126, "count": len(gp),
                          "type": "VEC3", "min": gp.min(axis=0).tolist(), "max": gp.max(axis=0).tolist()})
        accessors.append({"bufferView": add(gn.tobytes(), 34962), "componentType": 5126, "count": len(gn),
                          "type": "VEC3"})
        accessors.append({"bufferView": add(idx.astype(np.uint32).tobytes(), 34963), "componentType": 5125,
                          "count": len(idx), "type": "SCALAR"})
        materials.append({"pbrMetallicRoughness": {"baseColorFactor": [*colour, 1.0], "metallicFactor": 0.1,
                                                   "roughnessFactor": 0.5}})
        primitives.append({"attributes": {"POSITION": a_pos, "NORMAL": a_pos + 1}, "indices": a_pos + 2,
                           "material": len(materials) - 1})
    while len(binary) % 4:
        binary.append(0)
    doc = {"asset": {"version": "2.0", "generator": "lfd-panda sim.faces.meshes"}, "scene": 0,
           "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}], "meshes": [{"primitives": primitives}],
           "materials": materials, "accessors": accessors, "bufferViews": views,
           "buffers": [{"byteLength": len(binary)}]}
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return (struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(text), 0x4E4F534A) + text
            + struct.pack("<II", len(binary), 0x004E4942) + bytes(binary))


# ---------------------------------------------------------------- converted once, served to every viewer
CONVERTER_VERSION = 1          # bump when obj_to_glb's output changes: the disk cache is keyed by it


def cache_dir() -> Path:
    """Where converted meshes are kept between runs (``$XDG_CACHE_HOME/lfd-panda/meshes``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "lfd-panda" / "meshes"


class PandaAssets:
    """The GLB of every Panda link by URI, all converted when made — before the robot ticks, so no
    conversion ever competes with the 1 kHz loop — or read from the disk cache (keyed by the OBJ's
    bytes and :data:`CONVERTER_VERSION`; ~3 s of CPU the first time on a machine, milliseconds after).
    Also the asset handler of a Foxglove server: ``assets(uri)`` (thread-safe: read-only after init)."""

    def __init__(self, cache: Path | None = None) -> None:
        self.visuals = panda_visuals()
        self._glb = {lv.uri: _converted(lv.mesh, cache_dir() if cache is None else cache) for lv in self.visuals}
        self._lock = threading.Lock()
        self.served = 0                       # bytes handed to viewers

    def glb(self, uri: str) -> bytes | None:
        data = self._glb.get(uri)
        if data is not None:
            with self._lock:
                self.served += len(data)
        return data

    def __call__(self, uri: str) -> bytes | None:
        return self.glb(uri)

    @property
    def total_bytes(self) -> int:
        return sum(len(d) for d in self._glb.values())


def _converted(obj: Path, cache: Path) -> bytes:
    key = hashlib.sha256(obj.read_bytes() + f"v{CONVERTER_VERSION}".encode()).hexdigest()[:24]
    cached = cache / f"{obj.stem}-{key}.glb"
    try:
        return cached.read_bytes()
    except OSError:
        pass
    data = obj_to_glb(obj)
    try:                                         # a cache that cannot be written costs time, not the view
        cache.mkdir(parents=True, exist_ok=True)
        tmp = cached.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_bytes(data)
        tmp.replace(cached)
    except OSError:
        pass
    return data
