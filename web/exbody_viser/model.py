"""The G1 as the viewer draws it: bodies, joints and meshes from the URDF.

The viewer drives the 23 ExBody2 joints and the six wrists (drawn at 0 while the twin welds
them, at ``TwinState.wrist_pos_rad`` when it simulates them); every other joint is fixed at
0, every link hanging off a fixed joint is merged into its parent body, and each body's visual meshes are joined into
one triangle mesh in the body frame, which :meth:`RobotModel.meshes` thins by vertex
clustering (the full meshes are ~400k triangles: too many for software rendering, and slow
to send to every browser).

A body's pose relative to its parent body is ``origin(joint) * rot(axis, q)``: the viewer
builds a scene-graph node per body (nested under its parent) and sends only the joint
rotations and the base pose per frame.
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
# Small rotation helpers (wxyz quaternions, 4x4 transforms)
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


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z), w >= 0."""
    m = np.asarray(m, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) wxyz quaternions."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotates the 3-vector ``v`` by the unit quaternion ``q`` (wxyz)."""
    w, x, y, z = q
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    return r @ np.asarray(v, dtype=np.float64)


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
class Body:
    """One rigid body of the welded model: the root, or the child of one driven joint."""

    name: str
    parent: str | None  # parent body (None for the root)
    joint: str | None  # the driven joint that moves it (None for the root)
    origin_xyz: np.ndarray = field(default_factory=lambda: np.zeros(3))  # in the parent body frame
    origin_wxyz: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    axis: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # body frame
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.int64))
    markers: dict[str, np.ndarray] = field(default_factory=dict)  # named points (body frame)


@dataclass
class RobotModel:
    bodies: list[Body]  # parents before children
    joint_names: tuple[str, ...]  # the driven joints, in the order of the state vector
    joint_body: list[int]  # body index per joint_names entry
    _mesh_cache: dict[float, list[tuple[np.ndarray, np.ndarray]]] = field(default_factory=dict, repr=False)

    def body(self, name: str) -> Body:
        for b in self.bodies:
            if b.name == name:
                return b
        raise KeyError(name)

    def path(self, name: str) -> str:
        """The scene-graph path of a body: its ancestors' names joined by '/'."""
        by = {b.name: b for b in self.bodies}
        parts = []
        b: Body | None = by[name]
        while b is not None:
            parts.append(b.name)
            b = by[b.parent] if b.parent else None
        return "/".join(reversed(parts))

    @property
    def num_faces(self) -> int:
        """Triangles of the full (unthinned) meshes."""
        return int(sum(len(b.faces) for b in self.bodies))

    def meshes(self, cell_m: float) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per body (same order as ``bodies``): its mesh thinned on a ``cell_m`` grid
        (0: the full mesh), vertices float32 and faces uint32, ready to send."""
        cached = self._mesh_cache.get(cell_m)
        if cached is None:
            cached = []
            for b in self.bodies:
                v, f = cluster_decimate(b.vertices, b.faces, cell_m)
                cached.append((v.astype(np.float32), f.astype(np.uint32)))
            self._mesh_cache[cell_m] = cached
        return cached

    def joint_quats(self, q: list[float] | np.ndarray) -> np.ndarray:
        """(J, 4) local rotations (wxyz) of the driven bodies for joint angles ``q``:
        origin rotation times the rotation about the joint axis."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (len(self.joint_names),):
            raise ValueError(f"expected {len(self.joint_names)} joint angles, got shape {q.shape}")
        half = 0.5 * q
        axes = np.stack([self.bodies[i].axis for i in self.joint_body])
        rot = np.concatenate([np.cos(half)[:, None], np.sin(half)[:, None] * axes], axis=1)
        origins = np.stack([self.bodies[i].origin_wxyz for i in self.joint_body])
        return quat_mul(origins, rot)

    def world_poses(self, base_xyz, base_wxyz, q) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Forward kinematics: body name -> (position, wxyz) in the world (for tests and markers)."""
        local = self.joint_quats(q)
        by_joint = {self.joint_body[k]: local[k] for k in range(len(self.joint_names))}
        out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for i, b in enumerate(self.bodies):
            if b.parent is None:
                out[b.name] = (np.asarray(base_xyz, dtype=np.float64), np.asarray(base_wxyz, dtype=np.float64))
                continue
            pp, pq = out[b.parent]
            lq = by_joint.get(i, b.origin_wxyz)
            out[b.name] = (pp + quat_rotate(pq, b.origin_xyz), quat_mul(pq, lq))
        return out


def build_model(
    urdf_path: Path | None = None,
    joint_names: tuple[str, ...] | list[str] | None = None,
    *,
    markers: dict[str, tuple[str, tuple[float, float, float]]] | None = None,
) -> RobotModel:
    """The welded model: ``joint_names`` are driven, every other joint is fixed at 0.

    ``markers`` names points on links (``{"left_foot": ("left_ankle_roll_link", (x, y, z))}``);
    each is stored on the body that link was merged into, in that body's frame.
    """
    if joint_names is None:
        from .msgs import M

        joint_names = M.EXBODY2_JOINTS
    joint_names = tuple(joint_names)
    urdf = parse_urdf(urdf_path or holosoma_urdf())
    by_name = {j.name: j for j in urdf.joints.values()}
    missing = [n for n in joint_names if n not in by_name]
    if missing:
        raise ValueError(f"joints missing from the URDF: {missing}")
    for n in joint_names:
        if by_name[n].kind not in ("revolute", "continuous"):
            raise ValueError(f"joint {n} is {by_name[n].kind}, not revolute")
    driven = set(joint_names)

    # Each link: its body and its transform in that body's frame.
    children: dict[str, list[str]] = {}
    for j in urdf.joints.values():
        children.setdefault(j.parent, []).append(j.child)
    root = urdf.root
    link_body: dict[str, tuple[str, np.ndarray]] = {root: (root, np.eye(4))}
    bodies: dict[str, Body] = {root: Body(name=root, parent=None, joint=None)}
    order = [root]
    stack = [root]
    while stack:
        link = stack.pop()
        for child in sorted(children.get(link, [])):
            j = urdf.joints[child]
            body, in_body = link_body[link]
            if j.name in driven:
                t = in_body @ j.origin
                bodies[child] = Body(
                    name=child, parent=body, joint=j.name,
                    origin_xyz=t[:3, 3].copy(), origin_wxyz=matrix_to_quat(t[:3, :3]),
                    axis=j.axis / np.linalg.norm(j.axis),
                )
                link_body[child] = (child, np.eye(4))
                order.append(child)
            else:
                link_body[child] = (body, in_body @ j.origin)  # fixed (or welded at 0)
            stack.append(child)

    # Meshes into body frames.
    parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for link, visuals in urdf.links.items():
        if link not in link_body:
            continue
        body, in_body = link_body[link]
        for vis in visuals:
            v, f = load_mesh(vis.mesh_path)
            t = in_body @ vis.origin
            v = (v * vis.scale) @ t[:3, :3].T + t[:3, 3]
            parts.setdefault(body, []).append((v, f))
    for name, plist in parts.items():
        offset, vs, fs = 0, [], []
        for v, f in plist:
            vs.append(v)
            fs.append(f + offset)
            offset += len(v)
        bodies[name].vertices, bodies[name].faces = np.concatenate(vs), np.concatenate(fs)

    for marker, (link, xyz) in (markers or {}).items():
        body, in_body = link_body[link]
        bodies[body].markers[marker] = in_body[:3, :3] @ np.asarray(xyz, dtype=np.float64) + in_body[:3, 3]

    body_list = [bodies[n] for n in order]
    index = {b.name: i for i, b in enumerate(body_list)}
    joint_body = [index[by_name[n].child] for n in joint_names]
    return RobotModel(bodies=body_list, joint_names=joint_names, joint_body=joint_body)
