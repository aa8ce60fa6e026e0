"""A two-handle faucet (turn_tap) as a generated URDF.

Faucet frame: origin on the table top under the central column, z up, the spout pointing along
-x (the faucet's front), the *left* handle at +y and the *right* handle at -y (the faucet's own
left and right as seen by someone standing in front of it, facing it). Each handle is a cross bar
on a revolute joint with a vertical axis on top of a pedestal. At rest the bar points along the
faucet's y axis, so a top-down gripper closing along the faucet's x axis grips it across its
width and turns it by rotating its yaw: the finger pads push on the bar's faces (no reliance on
friction).

The central column and spout stay below the hand when it grips a handle (the hand is ~20 cm long
along the closing direction, 3.5 cm above the tool point): after a 100 degree turn its long side
points at the column and would hit a taller one.
"""
from __future__ import annotations

from peract_data.sim.urdf import Box, Cylinder, Joint, Link, write_urdf

HANDLE_OFFSET_Y = 0.11     # handle axes at faucet y = +-0.11 m
PEDESTAL_TOP = 0.10        # joint height: the top of each pedestal
BAR_SIZE = (0.018, 0.08, 0.025)   # x (width, gripped), y (length), z (height), metres
BAR_GAP = 0.002            # bar bottom above the joint
BAR_CENTER_Z = PEDESTAL_TOP + BAR_GAP + BAR_SIZE[2] / 2   # 0.1145 in the faucet frame
HANDLE_MASS = 0.15
HANDLE_LIMIT = 2.6         # rad either way: room for the >= 90 degree turn, never a free spin
HANDLE_DAMPING = 0.05
HANDLE_FRICTION_TORQUE = 0.05  # N m, a velocity motor set by the task; more wedges the fingers open

CHROME = (0.78, 0.8, 0.83, 1.0)
HANDLE_RGBA = (0.25, 0.28, 0.32, 1.0)
JOINT_NAMES = {"left": "left_handle_joint", "right": "right_handle_joint"}
# Joint indices in the loaded body: the joints are written in this order (left first).
JOINT_INDEX = {"left": 0, "right": 1}


def tap_urdf() -> str:
    """Write (once) and return the path of the faucet URDF."""
    base = Link("faucet_base", mass=2.0, shapes=[
        Box((0.10, 0.30, 0.02), xyz=(0.0, 0.0, 0.01), rgba=CHROME),
        Cylinder(0.02, 0.09, xyz=(0.0, 0.0, 0.065), rgba=CHROME),           # column, top 0.11
        Box((0.10, 0.024, 0.02), xyz=(-0.05, 0.0, 0.10), rgba=CHROME),      # spout along -x
        Box((0.02, 0.02, 0.015), xyz=(-0.092, 0.0, 0.085), rgba=CHROME),    # spout nozzle
        Cylinder(0.018, PEDESTAL_TOP - 0.02, xyz=(0.0, HANDLE_OFFSET_Y, 0.02 + (PEDESTAL_TOP - 0.02) / 2),
                 rgba=CHROME),
        Cylinder(0.018, PEDESTAL_TOP - 0.02, xyz=(0.0, -HANDLE_OFFSET_Y, 0.02 + (PEDESTAL_TOP - 0.02) / 2),
                 rgba=CHROME),
    ])
    links = [base]
    joints = []
    for side, sign in (("left", 1.0), ("right", -1.0)):
        links.append(Link(f"{side}_handle", mass=HANDLE_MASS, shapes=[
            Box(BAR_SIZE, xyz=(0.0, 0.0, BAR_GAP + BAR_SIZE[2] / 2), rgba=HANDLE_RGBA),
            # A small cap on the axis marks the hub (visual only, inside the bar's footprint).
            Cylinder(0.008, 0.004, xyz=(0.0, 0.0, BAR_GAP + BAR_SIZE[2] + 0.002), rgba=CHROME, collision=False),
        ]))
        joints.append(Joint(JOINT_NAMES[side], "revolute", "faucet_base", f"{side}_handle",
                            xyz=(0.0, sign * HANDLE_OFFSET_Y, PEDESTAL_TOP), axis=(0.0, 0.0, 1.0),
                            lower=-HANDLE_LIMIT, upper=HANDLE_LIMIT, damping=HANDLE_DAMPING, friction=0.0))
    return write_urdf("faucet", links, joints)
