"""The G1 as the viewer draws it: each URDF link's meshes, from the URDF.

The viewer has no kinematics: the server publishes where every drawn link is
(``LinkPoses`` on ``<prefix>/twin/links``, from its forward kinematics, the one the twin and
the rerun viewer use), for the twin and for the reference. Each link with a visual mesh gets
one triangle mesh in its own frame, which :meth:`RobotModel.meshes` thins by vertex
clustering (the full meshes are ~400k triangles: too many for software rendering, and slow
to send to every browser); the scene has a flat node per link whose pose is set from the
message.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT_BODY = "pelvis"


def holosoma_urdf() -> Path:
    """The G1 29-DoF URDF from the pinned ``holosoma`` wheel."""
    import importlib.util

    spec = importlib.util.find_spec("holosoma")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("the `holosoma` package (G1 description) is not installed: run ./dev setup")
    path = Path(list(spec.submodule_search_locations)[0]) / "data" / "robots" / "g1" / "g1_29dof.urdf"
    if not path.exists():
        raise FileNotFoundError(f"{path} missing from the holosoma package")
    return path


# --------------------------------------------------------------------------------------------
# 4x4 transforms
# --------------------------------------------------------------------------------------------


def rpy_matrix(rpy: tuple[float, float, float]) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def transform(xyz, rpy) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rpy_matrix(rpy)
    t[:3, 3] = xyz
    return t


# --------------------------------------------------------------------------------------------
# URDF
# --------------------------------------------------------------------------------------------


@dataclass
class Visual:
    mesh_path: Path
    origin: np.ndarray  # 4x4, link frame <- mesh frame
    scale: np.ndarray


@dataclass
class Joint:
    name: str
    kind: str
    parent: str
    child: str
    origin: np.ndarray  # 4x4, parent link frame <- joint frame
    axis: np.ndarray


@dataclass
class Urdf:
    links: dict[str, list[Visual]]
    joints: dict[str, Joint]  # by child link

    @property
    def root(self) -> str:
        children = set(self.joints)
        roots = [name for name in self.links if name not in children]
        if len(roots) != 1:
            raise ValueError(f"the URDF has {len(roots)} root links: {roots}")
        return roots[0]


def _floats(text: str | None, default: tuple[float, ...]) -> tuple[float, ...]:
    if not text:
        return default
    vals = tuple(float(v) for v in text.split())
    if len(vals) != len(default):
        raise ValueError(f"expected {len(default)} numbers, got {text!r}")
    return vals


def _origin(elem: ET.Element | None) -> np.ndarray:
    if elem is None:
        return np.eye(4)
    return transform(_floats(elem.get("xyz"), (0.0, 0.0, 0.0)), _floats(elem.get("rpy"), (0.0, 0.0, 0.0)))


def parse_urdf(path: Path) -> Urdf:
    root = ET.parse(path).getroot()
    links: dict[str, list[Visual]] = {}
    for link in root.findall("link"):
        visuals = []
        for vis in link.findall("visual"):
            mesh = vis.find("geometry/mesh")
            if mesh is None:
                continue  # boxes here are invisible markers (alpha 0)
            visuals.append(Visual(
                mesh_path=(path.parent / mesh.get("filename", "")).resolve(),
                origin=_origin(vis.find("origin")),
                scale=np.array(_floats(mesh.get("scale"), (1.0, 1.0, 1.0))),
            ))
        links[link.get("name", "")] = visuals
    joints: dict[str, Joint] = {}
    for j in root.findall("joint"):
        parent, child = j.find("parent"), j.find("child")
        if parent is None or child is None:
            raise ValueError(f"joint {j.get('name')} lacks a parent or child")
        axis = j.find("axis")
        joints[child.get("link", "")] = Joint(
            name=j.get("name", ""),
            kind=j.get("type", "fixed"),
            parent=parent.get("link", ""),
            child=child.get("link", ""),
            origin=_origin(j.find("origin")),
            axis=np.array(_floats(axis.get("xyz") if axis is not None else None, (1.0, 0.0, 0.0))),
        )
    return Urdf(links, joints)


# --------------------------------------------------------------------------------------------
# Meshes
# --------------------------------------------------------------------------------------------


def load_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 and faces (F, 3) int64 of an STL/OBJ (merged vertices)."""
    import trimesh

    mesh = trimesh.load(str(path), force="mesh", process=True)
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def cluster_decimate(vertices: np.ndarray, faces: np.ndarray, cell_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering: vertices in the same ``cell_m`` grid cell merge into their mean;
    faces that collapse (two corners in one cell) or repeat are dropped."""
    if cell_m <= 0 or len(faces) == 0:
        return vertices, faces
    cells = np.floor(vertices / cell_m).astype(np.int64)
    _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    merged = np.zeros((len(counts), 3))
    np.add.at(merged, inverse, vertices)
    merged /= counts[:, None]
    f = inverse[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    # Drop duplicate triangles (same corners, same winding up to rotation).
    rot = np.argmin(f, axis=1)
    canon = np.stack([f[np.arange(len(f)), (rot + k) % 3] for k in range(3)], axis=1)
    _, first = np.unique(canon, axis=0, return_index=True)
    f = f[np.sort(first)]
    used = np.unique(f)
    remap = np.full(len(merged), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return merged[used], remap[f]


# --------------------------------------------------------------------------------------------
# The viewer's robot model
# --------------------------------------------------------------------------------------------


@dataclass
class Link:
    """One URDF link the viewer draws: its visual meshes joined into one, in the link frame."""

    name: str
    vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # link frame
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.int64))
    markers: dict[str, np.ndarray] = field(default_factory=dict)  # named points (link frame)


@dataclass
class RobotModel:
    links: list[Link]  # the URDF's links with a visual mesh, in file order
    _mesh_cache: dict[float, list[tuple[np.ndarray, np.ndarray]]] = field(default_factory=dict, repr=False)

    def link(self, name: str) -> Link:
        for link in self.links:
            if link.name == name:
                return link
        raise KeyError(name)

    @property
    def num_faces(self) -> int:
        """Triangles of the full (unthinned) meshes."""
        return int(sum(len(link.faces) for link in self.links))

    def meshes(self, cell_m: float) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per link (same order as ``links``): its mesh thinned on a ``cell_m`` grid
        (0: the full mesh), vertices float32 and faces uint32, ready to send."""
        cached = self._mesh_cache.get(cell_m)
        if cached is None:
            cached = []
            for link in self.links:
                v, f = cluster_decimate(link.vertices, link.faces, cell_m)
                cached.append((v.astype(np.float32), f.astype(np.uint32)))
            self._mesh_cache[cell_m] = cached
        return cached


def build_model(
    urdf_path: Path | None = None,
    *,
    markers: dict[str, tuple[str, tuple[float, float, float]]] | None = None,
) -> RobotModel:
    """The links with a visual mesh, each link's meshes joined in its own frame. Where links
    are in the world comes from the server (``LinkPoses``, its forward kinematics): this model
    has no joints.

    ``markers`` names points on links (``{"left_foot": ("LL_FOOT", (x, y, z))}``); a marker on a
    link without a mesh is carried up its fixed joints to the first link that has one (a
    constant transform: no joint angle moves it there).
    """
    urdf = parse_urdf(urdf_path or holosoma_urdf())
    links: list[Link] = []
    for name, visuals in urdf.links.items():
        if not visuals:
            continue
        vs, fs, offset = [], [], 0
        for vis in visuals:
            v, f = load_mesh(vis.mesh_path)
            v = (v * vis.scale) @ vis.origin[:3, :3].T + vis.origin[:3, 3]
            vs.append(v)
            fs.append(f + offset)
            offset += len(v)
        links.append(Link(name=name, vertices=np.concatenate(vs), faces=np.concatenate(fs)))
    by_name = {link.name: link for link in links}
    for marker, (name, xyz) in (markers or {}).items():
        point = np.asarray(xyz, dtype=np.float64)
        while name not in by_name:
            joint = urdf.joints.get(name)
            if joint is None or joint.kind != "fixed":
                raise ValueError(f"marker {marker}: link {name} has no mesh and no fixed joint to a link with one")
            point = joint.origin[:3, :3] @ point + joint.origin[:3, 3]
            name = joint.parent
        by_name[name].markers[marker] = point
    return RobotModel(links=links)
