"""Household objects for the table: mass and inertia computed from each collision mesh.

The scanned objects' URDFs carry a placeholder 0.1 kg; here each convex part of ``collision.obj``
is split into tetrahedra about its centroid to get volume, centre of mass and inertia tensor, and a
density gives the mass. A fresh URDF with those values (principal axes) is written next to a cache.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as p
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

log = logging.getLogger(__name__)

# Plausible bulk densities (kg/m^3) of the scanned objects' hulls; plastic fruit is hollow.
DENSITIES = {"plastic_": 250.0, "marker": 700.0, "soap": 1000.0, "glue": 600.0, "suger": 600.0,
             "remote": 600.0, "correction": 800.0, "cup": 150.0}
DEFAULT_DENSITY = 500.0
MASS_RANGE = (0.02, 0.6)  # kg; clamped so every object stays liftable by the 0.09 m gripper


@dataclass(frozen=True)
class MassProperties:
    volume: float
    mass: float
    centre_of_mass: np.ndarray  # (3,) in the mesh frame
    inertia: np.ndarray  # (3, 3) about the centre of mass
    #: (3, 3) columns: the principal axes in the mesh frame, by ascending inertia, right-handed. The URDF's
    #: inertial frame, and so the frame pybullet poses the body by: axis 0 is the long one, axis 2 the thinnest.
    principal_axes: np.ndarray
    principal_extent: np.ndarray  # (3,) size along ``principal_axes``
    principal_moments: np.ndarray  # (3,) the inertia about each of them


@dataclass(frozen=True)
class ObjectModel:
    name: str
    urdf_path: Path
    mass: MassProperties
    #: Euler angles of the body's frame (yaw apart) it lies in and stays in: see :func:`rest_orientations`
    rest_orientations: tuple[tuple[float, float, float], ...]


def read_convex_parts(path: Path) -> list[np.ndarray]:
    """Vertices of each ``o`` part of a (V-HACD style) collision OBJ."""
    parts: list[list[list[float]]] = [[]]
    for line in path.read_text().splitlines():
        if line.startswith("o ") and parts[-1]:
            parts.append([])
        elif line.startswith("v "):
            parts[-1].append([float(v) for v in line.split()[1:4]])
    return [np.asarray(p) for p in parts if len(p) >= 4]


def mass_properties(parts: list[np.ndarray], density: float) -> MassProperties:
    """Volume, centre of mass and inertia of the union of convex parts (overlaps counted twice)."""
    total_volume, first_moment = 0.0, np.zeros(3)
    second = np.zeros((3, 3))  # integral of x x^T dV about the mesh origin
    for vertices in parts:
        hull = ConvexHull(vertices)
        apex = vertices[hull.vertices].mean(axis=0)
        for simplex in hull.simplices:
            a, b, c = vertices[simplex]
            tetra = np.stack([apex, a, b, c])
            volume = abs(np.linalg.det(np.stack([a - apex, b - apex, c - apex]))) / 6.0
            if volume <= 0:
                continue
            total_volume += volume
            first_moment += volume * tetra.mean(axis=0)
            # exact second moment of a tetrahedron: V/20 (sum x_i x_i^T + (sum x_i)(sum x_i)^T)
            s = tetra.sum(axis=0)
            second += volume / 20.0 * (tetra.T @ tetra + np.outer(s, s))
    if total_volume <= 0:
        raise ValueError("collision mesh has no volume")
    com = first_moment / total_volume
    covariance = second / total_volume - np.outer(com, com)
    all_vertices = np.concatenate(parts)
    mass = float(np.clip(density * total_volume, *MASS_RANGE))
    inertia = mass * (np.trace(covariance) * np.eye(3) - covariance)
    moments, axes = np.linalg.eigh(inertia)
    if np.linalg.det(axes) < 0:
        axes[:, 0] *= -1
    return MassProperties(total_volume, mass, com, inertia, axes, np.ptp((all_vertices - com) @ axes, axis=0), moments)


def density_for(name: str) -> float:
    for key, density in DENSITIES.items():
        if key in name:
            return density
    return DEFAULT_DENSITY


def prepare_object(source_dir: Path, cache_dir: Path) -> ObjectModel:
    """Compute mass properties and write ``<cache>/<name>.urdf`` pointing at the source meshes."""
    name = source_dir.name
    properties = mass_properties(read_convex_parts(source_dir / "collision.obj"), density_for(name))
    eigenvalues = properties.principal_moments  # the URDF's diagonal inertia, in the principal frame
    rpy = Rotation.from_matrix(properties.principal_axes).as_euler("xyz")
    com = properties.centre_of_mass
    urdf = "\n".join([
        '<?xml version="1.0"?>',
        f'<robot name="{name}">',
        '<link name="baseLink">',
        '<contact><lateral_friction value="0.9"/><spinning_friction value="0.003"/><rolling_friction value="0.0001"/></contact>',
        f'<inertial><origin xyz="{com[0]:.6f} {com[1]:.6f} {com[2]:.6f}" rpy="{rpy[0]:.6f} {rpy[1]:.6f} {rpy[2]:.6f}"/>',
        f'<mass value="{properties.mass:.5f}"/>',
        f'<inertia ixx="{max(eigenvalues[0], 1e-7):.4e}" ixy="0" ixz="0" iyy="{max(eigenvalues[1], 1e-7):.4e}" iyz="0" '
        f'izz="{max(eigenvalues[2], 1e-7):.4e}"/></inertial>',
        f'<visual><geometry><mesh filename="{_render_mesh(source_dir)}"/></geometry></visual>',
        f'<collision><geometry><mesh filename="{(source_dir / "collision.obj").resolve()}"/></geometry></collision>',
        "</link>",
        "</robot>",
    ])
    cache_dir.mkdir(parents=True, exist_ok=True)
    path = cache_dir / f"{name}.urdf"
    path.write_text(urdf)
    log.debug("%s: volume %.1f cm^3, mass %.3f kg", name, properties.volume * 1e6, properties.mass)
    return ObjectModel(name=name, urdf_path=path, mass=properties,
                       rest_orientations=rest_orientations(name, urdf, path, properties.principal_extent))


def mesh_cache_dir() -> Path:
    """Where light meshes are kept between runs (``$XDG_CACHE_HOME/crowdgrasp/meshes``)."""
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "crowdgrasp" / "meshes"


def _render_mesh(source_dir: Path, face_budget: int = 2500) -> Path:
    """A light copy of the textured mesh, with its material and texture beside it (cached)."""
    source = source_dir / "textured.obj"
    stat = source.stat()
    key = hashlib.sha256(f"{source.resolve()}:{stat.st_size}:{stat.st_mtime_ns}:{face_budget}".encode()).hexdigest()[:16]
    target_dir = mesh_cache_dir() / f"{source_dir.name}-{key}"
    target = target_dir / "textured.obj"
    if target.exists():
        return target.resolve()
    target_dir.mkdir(parents=True, exist_ok=True)
    for extra in source_dir.iterdir():
        link = target_dir / extra.name
        if extra.suffix in (".mtl", ".png", ".jpg", ".jpeg") and not link.exists():
            try:
                link.symlink_to(extra.resolve())
            except FileExistsError:  # another bridge starting at the same time
                pass
    temporary = target_dir / f".textured.{os.getpid()}.obj"
    for cells in (24, 16, 12):
        if decimate_obj(source, temporary, cells) <= face_budget:
            break
    os.replace(temporary, target)  # atomic: concurrent starts never read a half-written mesh
    return target.resolve()


#: An object is never stood on a side more than this many times as tall as its thinner footprint side:
#: it would topple on landing and roll (off the table, or into a pose nobody asked for).
TOPPLE_RATIO = 2.0
#: A dropped object that tips further than this while it settles did not stay in the pose it was laid in.
SETTLE_TILT_DEGREES = 15.0
SETTLE_SECONDS = 2.0
#: Part of the rest-pose cache's key: a change to how rest poses are found invalidates what is cached.
REST_POSE_RULE = f"drop-{SETTLE_SECONDS}s-tilt-{SETTLE_TILT_DEGREES}-ratio-{TOPPLE_RATIO}-rolling-keeps-all"


def candidate_orientations(principal_extent: np.ndarray) -> list[tuple[float, float, float]]:
    """Euler angles of the body's frame that lay an object on one of its faces: flat on its broadest
    face, on its side, on its end; a side more than :data:`TOPPLE_RATIO` times as tall as the thinner
    side of its footprint is left out.

    pybullet poses a body by its inertial frame, whose axes :func:`mass_properties` sorts by ascending
    inertia (``principal_extent`` is the object's size along them), so zero angles leave axis 2, the
    thinnest, vertical; a quarter roll stands axis 1 vertical, a quarter pitch axis 0, the long one.
    The thinnest axis vertical always stays: the list is never empty.
    """
    options = (((0.0, 0.0, 0.0), 2), ((math.pi / 2, 0.0, 0.0), 1), ((0.0, math.pi / 2, 0.0), 0))
    kept = []
    for euler, vertical in options:
        footprint = [float(principal_extent[axis]) for axis in range(3) if axis != vertical]
        if principal_extent[vertical] <= TOPPLE_RATIO * min(footprint):
            kept.append(euler)
    return kept


def settled_tilt(urdf_path: Path, euler: tuple[float, float, float]) -> float:
    """Degrees the body's up axis tips when dropped laid at ``euler`` onto a floor and left for
    :data:`SETTLE_SECONDS` (the sim's step and solver; a cross-section too round or too narrow to
    stand on tips over: a bottle on its edge, a knife on its back)."""
    client = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, -9.81, physicsClientId=client)
        p.setTimeStep(1.0 / 240.0, physicsClientId=client)
        p.setPhysicsEngineParameter(numSolverIterations=30, physicsClientId=client)
        p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client), physicsClientId=client)
        body = p.loadURDF(str(urdf_path), physicsClientId=client)
        orientation = p.getQuaternionFromEuler(euler)
        p.resetBasePositionAndOrientation(body, [0, 0, 0.3], orientation, physicsClientId=client)
        low = p.getAABB(body, physicsClientId=client)[0][2]
        p.resetBasePositionAndOrientation(body, [0, 0, 0.3 - low + 0.003], orientation, physicsClientId=client)
        for _ in range(int(SETTLE_SECONDS * 240)):
            p.stepSimulation(physicsClientId=client)
        settled = p.getBasePositionAndOrientation(body, physicsClientId=client)[1]
    finally:
        p.disconnect(client)
    laid, now = Rotation.from_quat(orientation).as_matrix(), Rotation.from_quat(settled).as_matrix()
    vertical = int(np.argmax(np.abs(laid[2])))  # the body axis that was laid pointing up (or down)
    return float(np.degrees(np.arccos(min(1.0, abs(float(now[2, vertical]))))))


def rest_orientations(name: str, urdf: str, urdf_path: Path,
                      principal_extent: np.ndarray) -> tuple[tuple[float, float, float], ...]:
    """The :func:`candidate_orientations` an object stays in when dropped (all of them for an object
    that stays in none: a fruit that rolls), cached under :func:`mesh_cache_dir` by the URDF's text
    and the rule."""
    key = hashlib.sha256(f"{urdf}\n{REST_POSE_RULE}".encode()).hexdigest()[:16]
    cached = mesh_cache_dir() / "rest-poses" / f"{name}-{key}.json"
    try:
        return tuple(tuple(float(a) for a in euler) for euler in json.loads(cached.read_text()))  # type: ignore[misc]
    except (OSError, ValueError, TypeError):
        pass
    candidates = candidate_orientations(principal_extent)
    tilts = [settled_tilt(urdf_path, euler) for euler in candidates]
    # a round object rolls whichever way it is laid: every way is one of its continuum of rest poses
    kept = [euler for euler, tilt in zip(candidates, tilts) if tilt < SETTLE_TILT_DEGREES] or candidates
    log.debug("%s: rest poses %s (tilts %s deg)", name, kept, [round(t) for t in tilts])
    cached.parent.mkdir(parents=True, exist_ok=True)
    temporary = cached.with_suffix(f".{os.getpid()}.tmp")
    temporary.write_text(json.dumps(kept))
    os.replace(temporary, cached)  # atomic: two sims starting together never read half a file
    return tuple(kept)


def decimate_obj(source: Path, target: Path, cells_across: int = 24) -> int:
    """Write a vertex-clustered copy of a textured OBJ; returns its face count.

    The scans carry 10k-20k triangles each, which dominates TinyRenderer's frame time; clustering
    vertices on a grid (keeping each corner's own texture coordinate) cuts that tenfold.
    """
    positions: list[list[float]] = []
    header: list[str] = []
    texcoords: list[str] = []
    faces: list[list[tuple[int, str]]] = []
    for line in source.read_text().splitlines():
        if line.startswith("v "):
            positions.append([float(v) for v in line.split()[1:4]])
        elif line.startswith("vt "):
            texcoords.append(line)
        elif line.startswith("f "):
            corners = []
            for token in line.split()[1:]:
                index, _, rest = token.partition("/")
                corners.append((int(index) - 1, rest))
            for k in range(1, len(corners) - 1):  # fan-triangulate polygons
                faces.append([corners[0], corners[k], corners[k + 1]])
        elif line.startswith(("mtllib", "usemtl")):
            header.append(line)
    vertices = np.asarray(positions)
    cell = float(np.ptp(vertices, axis=0).max()) / cells_across
    keys = np.floor((vertices - vertices.min(axis=0)) / cell).astype(np.int64)
    _, cluster, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    cluster = cluster.reshape(-1)
    centres = np.zeros((counts.size, 3))
    np.add.at(centres, cluster, vertices)
    centres /= counts[:, None]
    kept = []
    for face in faces:
        ids = [int(cluster[v]) for v, _ in face]
        if len(set(ids)) == 3:
            kept.append(" ".join(f"{i + 1}/{rest}" if rest else f"{i + 1}" for i, (_, rest) in zip(ids, face)))
    mtl_lines = [h for h in header if h.startswith("mtllib")][:1]
    use_lines = [h for h in header if h.startswith("usemtl")][:1]
    body = [*mtl_lines, *(f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in centres), *texcoords, *use_lines,
            *(f"f {face}" for face in kept)]
    target.write_text("\n".join(body) + "\n")
    return len(kept)
