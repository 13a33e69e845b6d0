"""Occupancy maps as static scene points.

A robot's map (the YAML and image that ROS's ``map_saver`` writes, or a ``nav_msgs/OccupancyGrid``
message) becomes the ``[P, 2]`` points that a model with a point-cloud scene encoder reads
(``HSTConfig.scene_encoder='points'``): the occupied cells, at most one point per ``spacing``-metre square
(the mean of its occupied cells' centres), as the crowd recordings give their walls a point every 0.25 m
(``meta["scene_points"]``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .schema import DataFormatError

SPACING = 0.25  # metres between scene points, as the crowd's walls (hstorch.data.crowd)
OCCUPIED = 0.65  # a cell is a wall above this probability: map_server's default occupied_thresh


def occupied_points(occupied: np.ndarray, resolution: float, origin: Sequence[float] = (0.0, 0.0, 0.0),
                    spacing: float = SPACING) -> np.ndarray:
    """``[P, 2]`` float64 points (metres, the map's frame) of an occupancy grid.

    ``occupied``: ``[H, W]`` booleans, row ``i`` and column ``j`` the cell ``(j, i)`` cells from the origin
    along the grid's x and y (``OccupancyGrid.data``'s order: row 0 is the lowest y); ``resolution``:
    metres per cell; ``origin``: ``(x, y, yaw)``, the pose of cell (0, 0)'s outer corner. One point per
    ``spacing``-metre square of the grid holding an occupied cell, at the mean of their centres (every
    occupied cell's centre for a ``spacing`` at or below the resolution), in the order of the squares.
    """
    occupied = np.asarray(occupied, dtype=bool)
    if occupied.ndim != 2:
        raise ValueError(f"occupied must be an [H, W] grid, got shape {occupied.shape}")
    if not (resolution > 0 and math.isfinite(resolution)):
        raise ValueError(f"resolution must be a positive number of metres, got {resolution}")
    if not (spacing >= 0 and math.isfinite(spacing)):
        raise ValueError(f"spacing must be a number of metres >= 0, got {spacing}")
    rows, cols = np.nonzero(occupied)
    x, y = (cols + 0.5) * resolution, (rows + 0.5) * resolution  # [N] each, in the grid's axes
    if spacing > resolution and len(x):
        # One integer per square, ordered as its (column, row) of squares, so that a 1-D unique and two
        # weighted bincounts do what a unique over key pairs and np.add.at did 15x slower (a SLAM map is
        # re-read at each update).
        kx, ky = np.floor(x / spacing).astype(np.int64), np.floor(y / spacing).astype(np.int64)
        keys, square = np.unique(kx * (int(ky.max()) + 1) + ky, return_inverse=True)
        count = np.bincount(square, minlength=len(keys))
        x, y = np.bincount(square, x, len(keys)) / count, np.bincount(square, y, len(keys)) / count
    x0, y0, yaw = (float(v) for v in origin)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([x0 + c * x - s * y, y0 + s * x + c * y], 1)


def read_map_yaml(path: str | Path, spacing: float = SPACING) -> np.ndarray:
    """The occupied cells of a map saved by ROS's ``map_saver`` (``map.yaml`` naming its image) as
    :func:`occupied_points`, in the map's frame.

    The YAML's fields, as ROS's map_server reads them: ``image`` (a path relative to the YAML; PGM, PNG
    ...), ``resolution`` (m per pixel), ``origin`` (``[x, y, yaw]`` of the lower-left pixel), ``negate``
    (0 or 1), ``occupied_thresh`` (a cell is occupied when its occupancy, ``(255 - value) / 255`` or with
    ``negate`` ``value / 255``, is above it; 0.65 when absent) and ``mode`` (``trinary`` or ``scale``, read
    alike here, or ``raw``: the pixel value is the occupancy in percent, 0 to 100). Errors name the file
    and the field."""
    import yaml
    from PIL import Image

    f = Path(path)
    if not f.is_file():
        raise FileNotFoundError(f"{f}: no such file (a map: the YAML map_saver writes beside its image)")
    try:
        meta = yaml.safe_load(f.read_text())
    except yaml.YAMLError as e:
        raise DataFormatError(f"{f}: not YAML ({e})") from None
    if not isinstance(meta, dict):
        raise DataFormatError(f"{f}: a map YAML holds fields (image, resolution, origin), got {type(meta).__name__}")

    def field(name: str, default: object = None) -> object:
        if name not in meta and default is None:
            raise DataFormatError(f"{f}: field {name!r} is missing (a map YAML has image, resolution and origin)")
        return meta.get(name, default)

    def number(name: str, value: object) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise DataFormatError(f"{f}: field {name!r} must be a number, got {value!r}")
        return float(value)

    resolution = number("resolution", field("resolution"))
    if resolution <= 0:
        raise DataFormatError(f"{f}: field 'resolution' must be a positive number of metres per pixel, "
                              f"got {resolution}")
    origin = field("origin")
    if not isinstance(origin, list) or len(origin) not in (2, 3):
        raise DataFormatError(f"{f}: field 'origin' must be [x, y, yaw], got {origin!r}")
    origin = [number("origin", v) for v in origin] + [0.0] * (3 - len(origin))
    thresh = number("occupied_thresh", field("occupied_thresh", OCCUPIED))
    negate = field("negate", 0)
    if negate not in (0, 1, True, False):
        raise DataFormatError(f"{f}: field 'negate' must be 0 or 1, got {negate!r}")
    mode = field("mode", "trinary")
    if mode not in ("trinary", "scale", "raw"):
        raise DataFormatError(f"{f}: field 'mode' must be trinary, scale or raw, got {mode!r}")
    image = field("image")
    if not isinstance(image, str) or not image:
        raise DataFormatError(f"{f}: field 'image' must name the map's image file, got {image!r}")
    picture = Path(image) if Path(image).is_absolute() else f.parent / image
    if not picture.is_file():
        raise FileNotFoundError(f"{f}: field 'image' names {image!r}, which is not there ({picture})")
    try:
        with Image.open(picture) as im:
            rgb = np.asarray(im.convert("L") if mode == "raw" else im.convert("RGB"), dtype=np.float64)
    except OSError as e:
        raise DataFormatError(f"{picture}: not an image this reads ({e})") from None
    if mode == "raw":
        occupied = (rgb <= 100) & (rgb > 100 * thresh)
    else:
        value = rgb.mean(-1)  # map_server: the channels' mean
        occupancy = value / 255.0 if negate else (255.0 - value) / 255.0
        occupied = occupancy > thresh
    return occupied_points(occupied[::-1], resolution, origin, spacing)  # image row 0 is the top: the highest y
