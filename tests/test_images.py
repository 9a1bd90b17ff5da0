"""Image observations (occupancy grid, drivable area, top-down RGB) and the scene render."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from conftest import BUILTINS
from marl_drive.envs.core.raster import BACKGROUND, OTHER_EGO, PALETTE, ROAD, ROUTE, THIS_EGO
from marl_drive.scenarios import Mission

IMAGES = ("ego", "occupancy_grid", "drivable_area", "top_down_rgb")
MAIN = ("main_in", "accel", "main_out")
EMPTY = dict(density=0.0, flow_rate=0.0, ramp_flow_rate=0.0)


def two_egos(gap: float, **kw) -> dict:
    """Two egos in lane 0 of the merge's straight main road, `gap` metres apart."""
    return dict(
        n_agents=2,
        seed=0,
        observations=IMAGES,
        **EMPTY,
        **kw,
        missions=[
            Mission(MAIN, start_lane=0, start_pos=100.0, goal_pos=300.0),
            Mission(MAIN, start_lane=0, start_pos=100.0 + gap, goal_pos=300.0),
        ],
    )


@pytest.mark.parametrize("scenario", BUILTINS)
def test_parallel_api_with_images(make, scenario):
    env = make(scenario, n_agents=2, seed=0, observations=IMAGES, occupancy_size=32, rgb_size=48)
    parallel_api_test(env, num_cycles=60)
    obs, _ = env.reset(seed=0)
    o = obs["ego_0"]
    assert o["occupancy_grid"].shape == (32, 32, 1) and o["drivable_area"].shape == (32, 32, 1)
    assert o["top_down_rgb"].shape == (48, 48, 3) and o["top_down_rgb"].dtype == np.uint8


def test_occupancy_grid_marks_a_vehicle_ten_metres_ahead(make):
    res, size = 0.5, 64
    env = make("merge", **two_egos(10.0), occupancy_size=size, occupancy_resolution=res)
    obs, _ = env.reset(seed=0)
    occ = obs["ego_0"]["occupancy_grid"][..., 0]
    centre = size // 2
    ahead_row = centre - int(10.0 / res)  # heading up: 10 m ahead is 20 cells up
    assert occ[ahead_row - 1 : ahead_row + 1, centre - 1 : centre + 1].all()
    assert occ[centre - 1 : centre + 1, centre - 1 : centre + 1].all()  # the ego itself
    # 5 m long boxes: nothing between them (gap 5 m) and nothing beside or behind
    assert not occ[centre - 14 : centre - 6, :].any()
    assert not occ[centre + 8 :, :].any()
    assert not occ[:, : centre - 4].any() and not occ[:, centre + 4 :].any()
    # the vehicle ahead sees ego_0 ten metres behind it
    occ1 = obs["ego_1"]["occupancy_grid"][..., 0]
    assert occ1[centre + int(10.0 / res), centre] and not occ1[ahead_row, centre]


def test_drivable_area_follows_the_road(make):
    env = make("merge", **two_egos(30.0))
    obs, _ = env.reset(seed=0)
    drivable = obs["ego_0"]["drivable_area"][..., 0]
    centre = drivable.shape[0] // 2
    assert drivable[:, centre].all()  # straight road ahead and behind
    # the second lane is 3.2 m to the ego's left; beyond it, and right of lane 0, no road
    assert drivable[centre, centre - 6] and not drivable[centre, centre - 16]
    assert not drivable[centre, centre + 8]


def test_top_down_rgb_shows_the_ego_at_the_centre_in_its_colour(make):
    env = make("merge", **two_egos(10.0))
    obs, _ = env.reset(seed=0)
    img = obs["ego_0"]["top_down_rgb"]
    c = img.shape[0] // 2
    assert (img[c - 2 : c + 2, c - 1 : c + 1] == PALETTE[THIS_EGO]).all()
    assert (img[c - 20, c] == PALETTE[OTHER_EGO]).all()  # the other ego, 10 m ahead
    assert (img[c, c - 6] == PALETTE[ROAD]).all()  # road beside (lane 1 to the left)
    colours = {tuple(p) for p in img.reshape(-1, 3)}
    assert tuple(PALETTE[ROUTE]) in colours
    assert tuple(PALETTE[BACKGROUND]) not in colours  # no background traffic here


def test_background_vehicles_have_their_own_colour(make):
    env = make("loop", n_agents=1, seed=0, observations=IMAGES, rgb_size=128, rgb_resolution=0.5)
    env.reset(seed=0)
    for _ in range(30):
        obs, *_ = env.step({"ego_0": 0})
    colours = {tuple(p) for p in obs["ego_0"]["top_down_rgb"].reshape(-1, 3)}
    assert tuple(PALETTE[BACKGROUND]) in colours and tuple(PALETTE[THIS_EGO]) in colours


def test_images_rotate_with_the_ego(make):
    """On the ring the road curves, yet the ego always points up in its own images."""
    env = make("loop", n_agents=2, seed=0, observations=IMAGES, density=0.0)
    obs, _ = env.reset(seed=0)
    for agent in ("ego_0", "ego_1"):  # start on different ring edges, headings differ
        img = obs[agent]["top_down_rgb"]
        c = img.shape[0] // 2
        assert (img[c - 4 : c + 4, c] == PALETTE[THIS_EGO]).all()  # 5 m long, vertical
        assert not (img[c, c - 4 : c + 5] == PALETTE[THIS_EGO]).all(axis=1).all()  # not 4.5 m wide


def test_render_shows_the_whole_scene(make):
    env = make("intersection", n_agents=3, seed=0, render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8 and max(img.shape) <= 800
    assert (img == PALETTE[THIS_EGO]).all(axis=2).sum() >= 3  # the egos are drawn
    assert (img == 255).all(axis=2).any()  # their white id labels
    env.close()
    with pytest.raises(RuntimeError, match="reset"):
        env.render()
