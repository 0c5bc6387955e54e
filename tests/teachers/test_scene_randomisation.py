"""Scene-level randomisation of sim-lseg training scans (``teacher-data --randomise``): seeded per scene,
and off by default, where the renderer keeps the lights every evaluation scan was made with."""

from __future__ import annotations

import numpy as np
from pydrake.geometry import RenderEngineVtkParams

from f3rm_drake.commands.teacher_data import CAMERA_HEIGHT_OFFSET, scene_randomisation
from f3rm_drake.scan_path import ScanPathConfig
from f3rm_drake.systems.world import TABLE_LOOKS, TABLE_TEXTURE_RGB, WorldLook, random_look, render_engine_params


def test_the_default_look_is_the_evaluation_renderer():
    params = render_engine_params()
    assert WorldLook().table_rgb == TABLE_TEXTURE_RGB
    key, fill = params.lights
    assert (list(key.direction), key.intensity, key.frame) == ([0.3, 0.2, -1.0], 1.6, "world")
    assert (list(fill.direction), fill.intensity, fill.frame) == ([0.0, 0.0, 1.0], 0.8, "camera")
    assert np.allclose(params.default_clear_color, RenderEngineVtkParams().default_clear_color)
    assert [tuple(c) for c in (key.color.rgba, fill.color.rgba)] == [(1.0, 1.0, 1.0, 1.0)] * 2


def test_the_randomisation_is_seeded_per_scene_and_varies_what_it_says():
    assert scene_randomisation(20007)[2] == scene_randomisation(20007)[2]
    looks = [random_look(s) for s in range(20000, 20040)]
    assert len({lk.key_direction for lk in looks}) == 40 and len({lk.background_rgb for lk in looks}) == 40
    assert {lk.table_rgb for lk in looks} <= set(TABLE_LOOKS) and len({lk.table_rgb for lk in looks}) > 3
    assert all(lk.key_direction[2] < 0 for lk in looks)  # always from above
    offsets = [scene_randomisation(s)[1].heights[0] - ScanPathConfig().heights[0] for s in range(20000, 20040)]
    assert CAMERA_HEIGHT_OFFSET[0] <= min(offsets) < max(offsets) <= CAMERA_HEIGHT_OFFSET[1]
