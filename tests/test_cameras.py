"""Cameras: the stored K and T reproject depth to true world geometry."""
import numpy as np
import pybullet as p
import pytest

from peract_data.demos import CAMERA_NAMES
from peract_data.geometry import depth_to_points
from peract_data.sim.cameras import CameraRig
from peract_data.sim.world import HAND_LINK, SimConfig, World

BOX_HALF = (0.06, 0.06, 0.04)
BOX_CENTER = (0.5, 0.05, 0.04)


@pytest.fixture(scope="module")
def scene():
    world = World()
    box = world.add_box("box", BOX_HALF, BOX_CENTER, rgba=(0.9, 0.2, 0.2, 1), mass=0.0)
    rig = CameraRig(world.client, image_size=128)
    images = rig.render(world.link_pose(HAND_LINK))
    yield world, box, images
    world.close()


def test_four_paper_cameras(scene):
    _, _, images = scene
    assert tuple(images) == CAMERA_NAMES
    for im in images.values():
        assert im.rgb.shape == (128, 128, 3) and im.rgb.dtype == np.uint8
        assert im.depth.shape == (128, 128) and im.depth.dtype == np.float32
        assert im.mask.shape == (128, 128)
        assert np.allclose(im.extrinsics[3], [0, 0, 0, 1])
        assert np.allclose(im.extrinsics[:3, :3] @ im.extrinsics[:3, :3].T, np.eye(3), atol=1e-6)


def test_the_masks_name_the_table_robot_and_task_bodies_by_the_scene_constants(scene):
    """``peract_data.scene.TABLE_BODY`` and ``ROBOT_BODY`` are what the masks hold (the data layer
    reads masks without importing the simulator); a task's body has a larger id."""
    from peract_data.scene import ROBOT_BODY, TABLE_BODY

    world, box, images = scene
    assert (world.table, world.robot) == (TABLE_BODY, ROBOT_BODY) and box > ROBOT_BODY
    seen = set(np.unique(np.concatenate([im.mask.reshape(-1) for im in images.values()])).tolist())
    assert {TABLE_BODY, ROBOT_BODY, box} <= seen


def test_render_without_mask_gives_the_same_images(scene):
    world, _, images = scene
    rig = CameraRig(world.client, image_size=128)
    bare = rig.render(world.link_pose(HAND_LINK), with_mask=False)
    for name, im in images.items():
        assert bare[name].mask is None
        np.testing.assert_array_equal(bare[name].rgb, im.rgb)
        np.testing.assert_array_equal(bare[name].depth, im.depth)


@pytest.mark.parametrize("camera", CAMERA_NAMES)
def test_box_top_reprojects_to_true_height(scene, camera):
    """Points on the box's top face land at its true height within 5 mm: this fails with the
    textbook principal point (W/2-0.5, H/2-0.5) because TinyRenderer samples pixel corners."""
    _, box, images = scene
    im = images[camera]
    pts = depth_to_points(im.depth, im.intrinsics, im.extrinsics)
    on_box = (im.mask.reshape(-1) == box)
    top = BOX_CENTER[2] + BOX_HALF[2]
    # Top-face pixels: on the box and within the face's xy footprint, well inside the edges.
    inner = (np.abs(pts[:, 0] - BOX_CENTER[0]) < BOX_HALF[0] - 0.01) & \
            (np.abs(pts[:, 1] - BOX_CENTER[1]) < BOX_HALF[1] - 0.01) & (pts[:, 2] > top - 0.02)
    sel = on_box & inner
    assert sel.sum() >= 10, f"{camera} sees too little of the box top ({sel.sum()} px)"
    err = np.abs(pts[sel, 2] - top)
    assert np.percentile(err, 95) < 0.005, f"{camera}: p95 height error {np.percentile(err, 95) * 1000:.1f} mm"
    # The corner-sampled principal point is exact to the millimetre (the textbook one is ~3 mm off).
    assert np.median(err) < 0.001, f"{camera}: median height error {np.median(err) * 1000:.2f} mm"


def test_table_points_lie_on_table_plane(scene):
    _, _, images = scene
    world = scene[0]
    im = images["front"]
    pts = depth_to_points(im.depth, im.intrinsics, im.extrinsics)
    table = im.mask.reshape(-1) == world.table
    assert table.sum() > 1000
    assert np.median(np.abs(pts[table, 2])) < 0.005


def _robot_view(meshes: str):
    world = World(SimConfig(robot_visual_meshes=meshes))
    try:
        shapes = {s[4].decode() for s in p.getVisualShapeData(world.robot, physicsClientId=world.client)}
        images = CameraRig(world.client, image_size=128).render(world.link_pose(HAND_LINK))
        return shapes, {name: (im.mask == world.robot, im.depth) for name, im in images.items()}
    finally:
        world.close()


def test_low_poly_robot_is_drawn_where_the_detailed_one_is():
    low_shapes, low = _robot_view("collision")
    detailed_shapes, detailed = _robot_view("visual")
    assert all("/meshes/collision/" in s for s in low_shapes)
    assert any("/meshes/visual/" in s for s in detailed_shapes)
    for name in CAMERA_NAMES:
        (mask_low, depth_low), (mask_detailed, depth_detailed) = low[name], detailed[name]
        if mask_detailed.sum() < 20:
            continue  # this camera barely sees the arm
        iou = (mask_low & mask_detailed).sum() / (mask_low | mask_detailed).sum()
        assert iou > 0.8, f"{name}: the low-poly arm covers other pixels (IoU {iou:.2f})"
        both = mask_low & mask_detailed
        assert np.median(np.abs(depth_low[both] - depth_detailed[both])) < 0.01


def test_unknown_robot_meshes_is_refused():
    with pytest.raises(ValueError, match="robot_visual_meshes"):
        SimConfig(robot_visual_meshes="fancy")
