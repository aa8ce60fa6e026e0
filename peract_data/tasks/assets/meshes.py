"""Rigid bodies made of convex pieces (a triangle, a star, a crescent), generated in Python.

Boxes and cylinders cannot make a triangle, a star or a crescent without steps or gaps, so these
shapes are unions of convex prisms computed here (convex polygons extruded along z). The pieces
are written to one Wavefront OBJ file, one object per piece, under a content-addressed name beside
the generated URDFs; PyBullet turns each object of the file into one convex hull of a single compound
collision shape (a dynamic body may have no concave part), and draws the same file. Nothing is
read from outside the repository.

The body frame is the centre of mass of the union (pieces of uniform density), so that PyBullet's
base pose, which is the inertial frame, is the frame the geometry was written in minus
``centroid``: :func:`add_mesh_body` returns that offset.
"""
from __future__ import annotations

import numpy as np
import pybullet as p

from peract_data.sim.urdf import write_asset_text
from peract_data.sim.world import World


def _ccw(poly: np.ndarray) -> np.ndarray:
    x, y = poly[:, 0], poly[:, 1]
    area = 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    return poly if area > 0 else poly[::-1]


def prism(polygon, z0: float, z1: float) -> np.ndarray:
    """(2n, 3) vertices of a convex 2D polygon (n, 2) extruded from ``z0`` to ``z1``."""
    poly = _ccw(np.asarray(polygon, np.float64))
    n = len(poly)
    return np.vstack([np.column_stack([poly, np.full(n, z0)]), np.column_stack([poly, np.full(n, z1)])])


def _faces(n: int) -> list[tuple[int, ...]]:
    faces = [tuple(range(n - 1, -1, -1)), tuple(range(n, 2 * n))]
    faces += [(i, (i + 1) % n, n + (i + 1) % n, n + i) for i in range(n)]
    return faces


def obj_text(pieces: list[np.ndarray]) -> str:
    """Wavefront OBJ of the pieces (each a :func:`prism` vertex array: a bottom loop, then the top
    loop), one object each, triangles with flat normals."""
    lines: list[str] = []
    v_base = vn_base = 0
    for k, verts in enumerate(pieces):
        n = len(verts) // 2
        lines.append(f"o piece{k}")
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in verts]
        normals, tris = [], []
        for face in _faces(n):
            pts = verts[list(face)]
            normal = np.cross(pts[1] - pts[0], pts[2] - pts[0])
            if np.linalg.norm(normal) < 1e-12:
                normal = np.cross(pts[2] - pts[0], pts[3 % len(pts)] - pts[0])
            normals.append(normal / max(np.linalg.norm(normal), 1e-12))
            for j in range(1, len(face) - 1):
                tris.append((face[0], face[j], face[j + 1], len(normals) - 1))
        lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in normals]
        for a, b, c, m in tris:
            lines.append(f"f {v_base + a + 1}//{vn_base + m + 1} {v_base + b + 1}//{vn_base + m + 1} "
                         f"{v_base + c + 1}//{vn_base + m + 1}")
        v_base += len(verts)
        vn_base += len(normals)
    return "\n".join(lines) + "\n"


def write_obj(name: str, pieces: list[np.ndarray], directory: str | None = None) -> str:
    """Write the pieces to ``<directory>/<name>-<sha256 prefix>.obj`` unless it is there (atomic)."""
    return write_asset_text(name, obj_text(pieces), "obj", directory)


def centroid(pieces: list[np.ndarray]) -> np.ndarray:
    """Centre of mass of the union of the pieces at uniform density (overlaps counted twice:
    the pieces of these assets overlap by under a millimetre)."""
    from scipy.spatial import ConvexHull  # lazy: slow to import, and only mesh bodies need it

    total, moment = 0.0, np.zeros(3)
    for verts in pieces:
        hull = ConvexHull(verts)
        inner = verts.mean(axis=0)
        for simplex in hull.simplices:
            a, b, c = verts[simplex]
            vol = abs(np.dot(a - inner, np.cross(b - inner, c - inner))) / 6.0
            total += vol
            moment += vol * (inner + a + b + c) / 4.0
    return moment / total


def add_mesh_body(world: World, name: str, pieces: list[np.ndarray], position, quaternion, rgba,
                  mass: float, friction: float | None = None, fixed: bool = False,
                  asset: str | None = None) -> np.ndarray:
    """Add the union of ``pieces`` as one rigid body whose frame is its centre of mass.

    ``position``/``quaternion`` place the frame the pieces were written in; ``asset`` names the
    OBJ file (default: ``name``). Returns the centre of mass in that frame (the body pose PyBullet
    reports is that frame moved by it)."""
    com = centroid(pieces)
    shifted = [v - com for v in pieces]
    path = write_obj(asset or name, shifted)
    c = world.client
    col = p.createCollisionShape(p.GEOM_MESH, fileName=path, physicsClientId=c)
    vis = p.createVisualShape(p.GEOM_MESH, fileName=path, rgbaColor=rgba, physicsClientId=c)
    rot = np.array(p.getMatrixFromQuaternion(quaternion)).reshape(3, 3)
    body = p.createMultiBody(0.0 if fixed else mass, col, vis, basePosition=(np.asarray(position) + rot @ com).tolist(),
                             baseOrientation=list(quaternion), physicsClientId=c)
    p.changeDynamics(body, -1, lateralFriction=world.config.lateral_friction if friction is None else friction,
                     physicsClientId=c)
    world.add_body(name, body, movable=not fixed)
    return com
