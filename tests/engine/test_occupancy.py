from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from engine import GridConfig, LogOddsGrid, MapFormatError, OccupancyMap
from engine.io import load_rgbd_folder
from engine.occupancy import FREE, OCCUPIED, UNKNOWN
from engine.synthetic import Box, camera_pose, render
from tests.engine.scene import K_SMALL


def test_paper_map_loads_as_nav2_reads_it(fixtures: Path) -> None:
    m = OccupancyMap.load(fixtures / "paper-map1" / "map.yaml")
    assert (m.width, m.height, m.resolution, m.origin) == (426, 205, 0.05, (-6.62, -6.35, 0.0))
    assert (m.free_thresh, m.occupied_thresh) == (0.196, 0.65)
    img = cv2.imread(str(fixtures / "paper-map1" / "map.pgm"), cv2.IMREAD_UNCHANGED)
    # image row 0 is the top of the map: OccupancyGrid row height-1
    expected = {254: FREE, 0: OCCUPIED, 205: UNKNOWN}
    for (r, c), v in np.ndenumerate(img[::37, ::41]):
        assert m.data[m.height - 1 - r * 37, c * 41] == expected[int(v)]
    counts = m.counts()
    assert counts == {
        "free": int((img == 254).sum()),
        "occupied": int((img == 0).sum()),
        "unknown": int((img == 205).sum()),
    }


def test_save_load_round_trip_reproduces_every_cell(fixtures: Path, tmp_path: Path) -> None:
    m = OccupancyMap.load(fixtures / "paper-map1" / "map.yaml")
    for mode in ("trinary", "scale", "raw"):
        back = OccupancyMap.load(m.save(tmp_path / mode, mode=mode))
        np.testing.assert_array_equal(back.data, m.data, err_msg=mode)
        assert back.origin == m.origin and back.resolution == m.resolution
    original = cv2.imread(str(fixtures / "paper-map1" / "map.pgm"), cv2.IMREAD_UNCHANGED)
    written = cv2.imread(str(tmp_path / "trinary.pgm"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(written, original)  # byte-identical pixels to Nav2's own saver


def test_unknown_stays_unknown_even_with_a_high_free_threshold(tmp_path: Path) -> None:
    data = np.array([[-1, 0, 100], [10, 50, 90]], np.int8)
    m = OccupancyMap(data, 0.1, (1.0, 2.0, 0.5), occupied_thresh=0.65, free_thresh=0.25)
    back = OccupancyMap.load(m.save(tmp_path / "m"))
    np.testing.assert_array_equal(back.data, [[-1, 0, 100], [0, -1, 100]])


def test_world_to_cell_respects_origin_and_rotation() -> None:
    m = OccupancyMap(np.zeros((10, 20), np.int8), 0.5, (1.0, 2.0, math.pi / 2))
    col, row = m.world_to_cell([[1.0 - 0.75, 2.0 + 0.25]])  # 0.25 m along the grid x (map +y), 0.75 along grid y
    assert (int(col[0]), int(row[0])) == (0, 1)
    np.testing.assert_allclose(m.cell_to_world([0], [1]), [[1.0 - 0.75, 2.0 + 0.25]])


@pytest.mark.parametrize(
    ("yaml_text", "message"),
    [
        ("image: x.pgm\nresolution: 0.05\n", "missing required fields"),
        (
            "image: nope.pgm\nresolution: 0.05\norigin: [0, 0, 0]\noccupied_thresh: 0.65\nfree_thresh: 0.2\n",
            "cannot read",
        ),
        ("image: x.pgm\nresolution: 0.05\norigin: [0, 0]\noccupied_thresh: 0.65\nfree_thresh: 0.2\n", "origin"),
        (
            "image: x.pgm\nresolution: 0.05\norigin: [0,0,0]\noccupied_thresh: 0.6\nfree_thresh: 0.2\nmode: odd\n",
            "mode",
        ),
        ("[1, 2", "cannot read map YAML"),
    ],
)
def test_bad_map_files_are_refused(tmp_path: Path, yaml_text: str, message: str) -> None:
    (tmp_path / "m.yaml").write_text(yaml_text)
    with pytest.raises(MapFormatError, match=message):
        OccupancyMap.load(tmp_path / "m.yaml")


def test_depth_frames_mark_walls_occupied_and_the_way_free() -> None:
    walls = [Box((4.0, 0.0, 1.5), (0.2, 6.0, 3.0))]
    grid = LogOddsGrid(GridConfig(resolution=0.05))
    for k in range(5):  # four misses bring a cell below the 0.196 free threshold
        T = camera_pose(0.1 * k, 0.0, 0.0)
        depth, _ = render(walls, K_SMALL, T)
        grid.integrate(depth, K_SMALL, T)
    occ = grid.to_occupancy_map()
    col, row = occ.world_to_cell([[3.92, 0.0], [2.0, 0.0], [-3.0, 0.0]])
    assert occ.data[row[0], col[0]] >= 65  # the wall's face
    assert 0 <= occ.data[row[1], col[1]] <= 19  # between camera and wall
    assert occ.data[row[2], col[2]] == UNKNOWN  # behind the camera
    x0 = grid.origin_xy[0]
    # Growing: a view far away extends the grid without losing what is known.
    T = camera_pose(12.0, 5.0, 0.0)
    depth, _ = render([Box((15.0, 5.0, 1.5), (0.2, 6.0, 3.0))], K_SMALL, T)
    grid.integrate(depth, K_SMALL, T)
    occ2 = grid.to_occupancy_map()
    assert occ2.width * occ2.resolution > 14.0
    c2, r2 = occ2.world_to_cell([[3.92, 0.0]])
    assert occ2.data[r2[0], c2[0]] >= 65 and grid.origin_xy[0] == x0


def test_built_grid_survives_save_and_load(tmp_path: Path) -> None:
    grid = LogOddsGrid()
    T = camera_pose(0.0, 0.0, 0.3)
    depth, _ = render([Box((3.0, 0.0, 1.5), (0.2, 4.0, 3.0))], K_SMALL, T)
    grid.integrate(depth, K_SMALL, T)
    occ = grid.to_occupancy_map()
    back = OccupancyMap.load(occ.save(tmp_path / "built"))
    np.testing.assert_array_equal(back.free_mask(), occ.free_mask())
    np.testing.assert_array_equal(back.occupied_mask(), occ.occupied_mask())
    np.testing.assert_array_equal(back.unknown_mask(), occ.unknown_mask())


def test_real_redwood_frames_build_a_grid(fixtures: Path) -> None:
    K, frames = load_rgbd_folder(fixtures / "redwood-rgbd")
    # Redwood's world has +y up; the map wants +z up, with the floor near z = 0.
    T_map_world = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, -0.13], [0, 0, 0, 1.0]])
    grid = LogOddsGrid(GridConfig(max_range_m=6.0))
    for f in frames:
        grid.integrate(f.depth_m, K, T_map_world @ f.T_world_camera)
    counts = grid.to_occupancy_map().counts()
    assert grid.frames == 5 and counts["free"] > 200 and counts["occupied"] > 100
