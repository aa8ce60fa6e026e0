"""The grill of ``meat_off_grill``: a box body with raised bars and a rim, as a fixed-base URDF.

One rigid link (nothing on a grill moves), origin at the centre of its footprint on the table
top, x along its long side. The bars run along y (across the meat, so that a lying drumstick
spans several of them); the rim stands above the bars so that meat has to be lifted out, not
slid off.
"""
from __future__ import annotations

from peract_data.sim.urdf import Box, Link, write_urdf

HALF_X = 0.18
"""Half of the footprint along the grill's x, metres."""
HALF_Y = 0.15
"""Half of the footprint along the grill's y (the meat goes off over a long side, +y or -y)."""
BODY_HEIGHT = 0.08
BAR_SIZE = 0.008
"""Square cross-section of a bar; the bars sit on the body, so their top is the cooking surface."""
BAR_PITCH = 0.025
RIM_HEIGHT = 0.03
"""Above the body top, i.e. 2.2 cm above the bars."""
RIM_THICKNESS = 0.01
MASS = 6.0

BAR_TOP = BODY_HEIGHT + BAR_SIZE
"""Height of the cooking surface above the table, metres."""
RIM_TOP = BODY_HEIGHT + RIM_HEIGHT
INNER_HALF_X = HALF_X - RIM_THICKNESS
INNER_HALF_Y = HALF_Y - RIM_THICKNESS

BODY_RGBA = (0.12, 0.12, 0.13, 1.0)
BAR_RGBA = (0.55, 0.55, 0.58, 1.0)
RIM_RGBA = (0.2, 0.2, 0.22, 1.0)


def grill_urdf() -> str:
    """Path of the grill's URDF (written once, content-addressed)."""
    shapes = [Box((2 * HALF_X, 2 * HALF_Y, BODY_HEIGHT), (0.0, 0.0, BODY_HEIGHT / 2), BODY_RGBA)]
    rim_z = BODY_HEIGHT + RIM_HEIGHT / 2
    for sign in (-1.0, 1.0):
        shapes.append(Box((2 * HALF_X, RIM_THICKNESS, RIM_HEIGHT),
                          (0.0, sign * (HALF_Y - RIM_THICKNESS / 2), rim_z), RIM_RGBA))
        shapes.append(Box((RIM_THICKNESS, 2 * INNER_HALF_Y, RIM_HEIGHT),
                          (sign * (HALF_X - RIM_THICKNESS / 2), 0.0, rim_z), RIM_RGBA))
    n_bars = int(2 * (INNER_HALF_X - BAR_PITCH / 2) / BAR_PITCH) + 1
    x0 = -(n_bars - 1) * BAR_PITCH / 2
    for i in range(n_bars):
        shapes.append(Box((BAR_SIZE, 2 * INNER_HALF_Y, BAR_SIZE),
                          (x0 + i * BAR_PITCH, 0.0, BODY_HEIGHT + BAR_SIZE / 2), BAR_RGBA))
    return write_urdf("grill", [Link("grill", shapes, mass=MASS)], [])
