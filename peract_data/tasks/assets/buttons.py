"""A push button (push_buttons) as a generated URDF: a fixed square housing and a round coloured
cap on a prismatic joint along z.

The cap returns up by itself: the task enables a POSITION_CONTROL motor on the joint (target 0,
a few newtons of force) after ``World.load_urdf`` has released every joint motor. It acts as a
stiff spring with a force cap: a closed gripper pushing down overcomes it, and the cap comes back
up when the gripper lifts. The cap has real mass (a 20 g cap overran its joint limit under contact).
"""
from __future__ import annotations

from peract_data.sim.urdf import Box, Cylinder, Joint, Link, write_urdf

HOUSING_SIZE = (0.07, 0.07, 0.02)     # full extents, metres; its top is the joint height
CAP_RADIUS = 0.024
CAP_HEIGHT = 0.014
CAP_TRAVEL = 0.012                    # the cap can go this far down
CAP_MASS = 0.1
CAP_REST_TOP = HOUSING_SIZE[2] + CAP_HEIGHT   # 0.034: the cap's top at rest, button frame
SPRING_FORCE = 5.0                    # N, the return motor's force cap
PRESS_THRESHOLD = 0.005               # m down: counts as a press (~40 % of the travel)
RELEASE_THRESHOLD = 0.0025            # m down: above this the press is over (hysteresis)
HOUSING_RGBA = (0.32, 0.28, 0.24, 1.0)
CAP_JOINT = 0


def button_urdf(cap_rgba) -> str:
    """Write (once per colour) and return the path of a button URDF with a cap of ``cap_rgba``."""
    housing = Link("housing", mass=0.5, shapes=[
        Box(HOUSING_SIZE, xyz=(0.0, 0.0, HOUSING_SIZE[2] / 2), rgba=HOUSING_RGBA)])
    cap = Link("cap", mass=CAP_MASS, shapes=[
        Cylinder(CAP_RADIUS, CAP_HEIGHT, xyz=(0.0, 0.0, CAP_HEIGHT / 2), rgba=tuple(cap_rgba))])
    joint = Joint("cap_joint", "prismatic", "housing", "cap", xyz=(0.0, 0.0, HOUSING_SIZE[2]),
                  axis=(0.0, 0.0, 1.0), lower=-CAP_TRAVEL, upper=0.0, damping=1.0, friction=0.0)
    return write_urdf("button", [housing, cap], [joint])
