"""Occupancy maps as static scene points (hstorch.data.maps): grids, and the YAML and image ROS's map_saver
writes."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from PIL import Image

from hstorch.data.maps import occupied_points, read_map_yaml
from hstorch.data.schema import DataFormatError
from hstorch.deploy.predictor import read_scene_points


@settings(max_examples=60, deadline=None)
@given(grid=arrays(bool, st.tuples(st.integers(1, 12), st.integers(1, 12))),
       resolution=st.sampled_from([0.05, 0.1, 0.3]), spacing=st.sampled_from([0.0, 0.05, 0.25, 0.6]),
       origin=st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-math.pi, math.pi)))
def test_every_occupied_square_gives_one_point_at_its_cells_mean(grid, resolution, spacing, origin):
    """In the grid's own axes (the origin's pose undone) there is one point per spacing-square holding an
    occupied cell, at the mean of those cells' centres; every occupied cell's centre where the spacing
    is no coarser than the cells."""
    pts = occupied_points(grid, resolution, origin, spacing)
    x0, y0, yaw = origin
    c, s = math.cos(yaw), math.sin(yaw)
    d = pts - [x0, y0]
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1)  # [P, 2] the grid's axes
    rows, cols = np.nonzero(grid)
    centres = np.stack([(cols + 0.5) * resolution, (rows + 0.5) * resolution], 1)
    if spacing <= resolution:
        np.testing.assert_allclose(local, centres, atol=1e-9)
        return
    squares = np.floor(centres / spacing).astype(int)
    want = {tuple(k): centres[(squares == k).all(1)].mean(0) for k in np.unique(squares, axis=0)}
    assert len(local) == len(want)
    for p in local:
        key = tuple(np.floor(p / spacing + 1e-9).astype(int))  # a mean of cells in a square lies in it
        np.testing.assert_allclose(p, want[key], atol=1e-9)


def test_grid_arguments_are_checked():
    with pytest.raises(ValueError, match=r"\[H, W\] grid"):
        occupied_points(np.zeros(4, bool), 0.1)
    with pytest.raises(ValueError, match="resolution must be a positive"):
        occupied_points(np.zeros((2, 2), bool), 0.0)
    with pytest.raises(ValueError, match="spacing must be"):
        occupied_points(np.zeros((2, 2), bool), 0.1, spacing=float("nan"))
    assert occupied_points(np.zeros((3, 3), bool), 0.1).shape == (0, 2)


def write_map(folder, pixels: np.ndarray, text: str, name: str = "map.pgm"):  # noqa: ANN001, ANN201
    Image.fromarray(pixels.astype(np.uint8), mode="L").save(folder / name)
    (folder / "map.yaml").write_text(text)
    return folder / "map.yaml"


def a_room() -> np.ndarray:
    """A 40 x 60 pixel picture (map_saver's colours: 0 occupied, 254 free, 205 unknown) with a wall along
    its top row of pixels and one down its left column, the bottom-right corner unknown."""
    img = np.full((40, 60), 254)
    img[0, :] = 0  # the top row: the highest y
    img[:, 0] = 0
    img[30:, 50:] = 205
    return img


def test_a_saved_map_reads_as_its_walls_in_the_map_frame(tmp_path):
    """The image's top row is the map's highest y (map_saver writes it that way up); the origin is the
    lower-left pixel's corner; unknown cells are no walls; a point per spacing square."""
    f = write_map(tmp_path, a_room(), "image: map.pgm\nresolution: 0.05\norigin: [-1.0, 2.0, 0.0]\nnegate: 0\n"
                                      "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    pts = read_map_yaml(f, spacing=0.0)  # every occupied cell
    assert len(pts) == 60 + 40 - 1
    top = pts[np.isclose(pts[:, 1], 2.0 + 39.5 * 0.05)]
    np.testing.assert_allclose(np.sort(top[:, 0]), -1.0 + (np.arange(60) + 0.5) * 0.05)
    left = pts[np.isclose(pts[:, 0], -1.0 + 0.025)]
    np.testing.assert_allclose(np.sort(left[:, 1]), 2.0 + (np.arange(40) + 0.5) * 0.05)
    coarse = read_map_yaml(f)  # 0.25 m: 5 pixels a square; the top wall's 60 pixels in 12, the left's 40 in 8
    assert len(coarse) == 12 + 8 - 1
    np.testing.assert_allclose(read_scene_points(f), coarse)  # the nodes' scene_points file
    np.testing.assert_allclose(read_scene_points(f, spacing=0.0), pts)


def test_negate_raw_rotation_and_the_threshold_read_as_map_server_reads_them(tmp_path):
    img = a_room()
    base = "image: map.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\n"
    plain = read_map_yaml(write_map(tmp_path, img, base), spacing=0.0)
    # negate: white is occupied
    np.testing.assert_allclose(read_map_yaml(write_map(tmp_path, 255 - img, base + "negate: 1\n"), spacing=0.0),
                               plain)
    # a threshold below the unknown grey's occupancy (205: 0.196) makes the unknown corner walls too
    assert len(read_map_yaml(write_map(tmp_path, img, base + "occupied_thresh: 0.1\n"), spacing=0.0)) == \
        len(plain) + 10 * 10
    # raw: the pixel is the occupancy in percent (255 unknown)
    raw = np.where(img == 0, 100, np.where(img == 205, 255, 0))
    np.testing.assert_allclose(read_map_yaml(write_map(tmp_path, raw, base + "mode: raw\n"), spacing=0.0), plain)
    # a turned origin turns the walls about it
    turned = read_map_yaml(write_map(tmp_path, img, "image: map.pgm\nresolution: 0.05\n"
                                                    f"origin: [1.0, -2.0, {math.pi / 2}]\n"), spacing=0.0)
    np.testing.assert_allclose(turned, np.stack([1.0 - plain[:, 1], -2.0 + plain[:, 0]], 1), atol=1e-9)
    # a PNG beside the YAML, named by an absolute path
    Image.fromarray(img.astype(np.uint8), mode="L").save(tmp_path / "other.png")
    (tmp_path / "abs.yaml").write_text(base.replace("map.pgm", str(tmp_path / "other.png")))
    np.testing.assert_allclose(read_map_yaml(tmp_path / "abs.yaml", spacing=0.0), plain)


@pytest.mark.parametrize(("text", "match"), [
    ("resolution: 0.05\norigin: [0, 0, 0]\n", "map.yaml: field 'image' is missing"),
    ("image: map.pgm\norigin: [0, 0, 0]\n", "map.yaml: field 'resolution' is missing"),
    ("image: map.pgm\nresolution: -0.05\norigin: [0, 0, 0]\n", "map.yaml: field 'resolution' must be a positive"),
    ("image: map.pgm\nresolution: fine\norigin: [0, 0, 0]\n", "map.yaml: field 'resolution' must be a number"),
    ("image: map.pgm\nresolution: 0.05\norigin: 3\n", r"map.yaml: field 'origin' must be \[x, y, yaw\]"),
    ("image: map.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 2\n", "map.yaml: field 'negate' must be 0 or 1"),
    ("image: map.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nmode: fancy\n", "map.yaml: field 'mode' must be"),
    ("image: [map.pgm\n", "map.yaml: not YAML"),
    ("- a\n- b\n", "map.yaml: a map YAML holds fields"),
])
def test_a_bad_map_yaml_names_the_file_and_field(tmp_path, text, match):
    f = write_map(tmp_path, a_room(), text)
    with pytest.raises(DataFormatError, match=match):
        read_map_yaml(f)


def test_a_missing_map_or_image_or_a_map_without_walls_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.yaml: no such file"):
        read_map_yaml(tmp_path / "nowhere.yaml")
    f = write_map(tmp_path, a_room(), "image: gone.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    with pytest.raises(FileNotFoundError, match="map.yaml: field 'image' names 'gone.pgm', which is not there"):
        read_map_yaml(f)
    (tmp_path / "gone.pgm").write_text("not an image")
    with pytest.raises(DataFormatError, match="gone.pgm: not an image"):
        read_map_yaml(f)
    empty = write_map(tmp_path, np.full((10, 10), 254), "image: map.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    assert read_map_yaml(empty).shape == (0, 2)
    with pytest.raises(ValueError, match="map.yaml: the map has no occupied cell"):
        read_scene_points(empty)
