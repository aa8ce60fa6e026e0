"""Articulated objects (drawers, buttons, taps) as URDF generated from Python.

PyBullet failed to load a long single-line URDF, so every XML element goes on its own line. Links
get real masses and box inertias: a 20 g part overran its joint limit under contact.
"""
from __future__ import annotations

import hashlib
import os
import re
import tempfile
from dataclasses import dataclass, field

from peract_data.storage import write_atomic


@dataclass
class Box:
    size: tuple[float, float, float]          # full extents, metres
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)
    collision: bool = True


@dataclass
class Cylinder:
    radius: float
    length: float
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)
    collision: bool = True


@dataclass
class Link:
    name: str
    shapes: list = field(default_factory=list)
    mass: float = 0.5


@dataclass
class Joint:
    name: str
    kind: str                                  # fixed | prismatic | revolute
    parent: str
    child: str
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    lower: float = 0.0
    upper: float = 0.0
    damping: float = 1.0
    friction: float = 0.0


def _fmt(v) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def _inertia(link: Link) -> tuple[float, float, float]:
    # Box inertia of the shapes' bounding box: close enough for dynamics, never degenerate.
    lo = [1e9] * 3
    hi = [-1e9] * 3
    for s in link.shapes:
        half = [d / 2 for d in s.size] if isinstance(s, Box) else [s.radius, s.radius, s.length / 2]
        for i in range(3):
            lo[i] = min(lo[i], s.xyz[i] - half[i])
            hi[i] = max(hi[i], s.xyz[i] + half[i])
    dx, dy, dz = [max(h - l, 0.01) for l, h in zip(lo, hi)] if link.shapes else (0.01, 0.01, 0.01)
    m = link.mass
    return m * (dy * dy + dz * dz) / 12, m * (dx * dx + dz * dz) / 12, m * (dx * dx + dy * dy) / 12


def _shape_lines(s, tag: str) -> list[str]:
    rpy = getattr(s, "rpy", (0.0, 0.0, 0.0))
    if isinstance(s, Box):
        geom = f'<box size="{_fmt(s.size)}"/>'
    else:
        geom = f'<cylinder radius="{s.radius:.6g}" length="{s.length:.6g}"/>'
    lines = [f"<{tag}>", f'<origin xyz="{_fmt(s.xyz)}" rpy="{_fmt(rpy)}"/>', "<geometry>", geom, "</geometry>"]
    if tag == "visual":
        lines += [f'<material name="m{abs(hash(tuple(s.rgba))) % 10**8}">', f'<color rgba="{_fmt(s.rgba)}"/>',
                  "</material>"]
    lines.append(f"</{tag}>")
    return lines


def urdf_text(name: str, links: list[Link], joints: list[Joint]) -> str:
    lines = ['<?xml version="1.0"?>', f'<robot name="{name}">']
    for link in links:
        ixx, iyy, izz = _inertia(link)
        lines += [f'<link name="{link.name}">', "<inertial>", '<origin xyz="0 0 0" rpy="0 0 0"/>',
                  f'<mass value="{link.mass:.6g}"/>',
                  f'<inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/>',
                  "</inertial>"]
        for s in link.shapes:
            lines += _shape_lines(s, "visual")
            if s.collision:
                lines += _shape_lines(s, "collision")
        lines.append("</link>")
    for j in joints:
        lines += [f'<joint name="{j.name}" type="{j.kind}">', f'<parent link="{j.parent}"/>',
                  f'<child link="{j.child}"/>', f'<origin xyz="{_fmt(j.xyz)}" rpy="{_fmt(j.rpy)}"/>']
        if j.kind != "fixed":
            lines += [f'<axis xyz="{_fmt(j.axis)}"/>',
                      f'<limit lower="{j.lower:.6g}" upper="{j.upper:.6g}" effort="100" velocity="2"/>',
                      f'<dynamics damping="{j.damping:.6g}" friction="{j.friction:.6g}"/>']
        lines.append("</joint>")
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def write_urdf(name: str, links: list[Link], joints: list[Joint], directory: str | None = None) -> str:
    """Write the URDF under a content-addressed name (so identical objects share one file)."""
    return write_urdf_text(name, urdf_text(name, links, joints), directory)


def write_urdf_text(name: str, text: str, directory: str | None = None) -> str:
    """Write ``text`` to ``<directory>/<name>-<sha256 prefix>.urdf`` (:func:`write_asset_text`)."""
    return write_asset_text(name, text, "urdf", directory)


def write_asset_text(name: str, text: str, suffix: str, directory: str | None = None) -> str:
    """Write ``text`` to ``<directory>/<name>-<sha256 prefix>.<suffix>`` unless it is there already;
    the rename makes the write atomic, so processes that race on the same file all see a complete one."""
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    directory = directory or os.path.join(tempfile.gettempdir(), "peract_urdf")
    os.makedirs(directory, exist_ok=True)
    path = os.path.join(directory, f"{name}-{digest}.{suffix}")
    if not os.path.exists(path):
        write_atomic(path, text)
    return path


def panda_urdf_path() -> str:
    """Path of ``franka_panda/panda.urdf`` shipped inside ``pybullet_data``."""
    import pybullet_data

    return os.path.join(pybullet_data.getDataPath(), "franka_panda", "panda.urdf")


def low_poly_panda_urdf(panda_urdf: str) -> str:
    """PyBullet's Panda with its collision meshes drawn in place of the visual ones.

    The collision meshes have a few percent of the visual ones' triangles, and TinyRenderer's cost
    is mostly the robot's triangles, so the cameras render several times faster. Links, joints,
    inertias and collision geometry are unchanged: only what the cameras see differs (a smoother,
    untextured white arm)."""
    with open(panda_urdf) as f:
        text = f.read()
    mesh_dir = os.path.join(os.path.dirname(os.path.abspath(panda_urdf)), "meshes", "collision")
    # Absolute paths: the written file lives in a temporary folder, not beside the meshes.
    text, n = re.subn(r"package://meshes/(?:visual|collision)/(\w+)\.obj",
                      lambda m: os.path.join(mesh_dir, f"{m.group(1)}.obj"), text)
    if n == 0:
        raise ValueError(f"{panda_urdf} has no package://meshes/ mesh to replace")
    return write_urdf_text("panda_low_poly", text)
