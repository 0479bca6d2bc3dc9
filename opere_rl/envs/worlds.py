"""The true worlds the simulator explores: floor plans from files and procedural worlds.

A :class:`World` is a grid of cells with the same geometry as
:class:`~opere_rl.mapping.grid.OccupancyGrid`: cell (row, col) covers world
x in [origin_x + col·res, origin_x + (col+1)·res) and y in
[origin_y + row·res, ...), so the row index grows with y. Each cell is a wall
(``occupied``), ``free``, or neither: outside the world (unknown space of a
SLAM map). Sensors treat walls and the outside alike: beams stop there.

Procedural worlds (:func:`corridor`, :func:`room`, :func:`mine`, :func:`cave`)
are generated from a seed, deterministically; each is one connected free
component inside a wall border, with a ``start`` pose of ≥ 0.5 m clearance.
"""

from __future__ import annotations

import dataclasses
import re
import warnings
from dataclasses import dataclass, field
from functools import cached_property, partial
from os import PathLike
from pathlib import Path
from typing import Any, Callable

import numpy as np
from scipy import ndimage

from opere_rl.errors import OpereError
from opere_rl.messages import Pose2D

#: The clearance (metres) of every procedural world's start pose.
START_CLEARANCE_M = 0.5
#: ROS map_server's default thresholds on p = (255 - value) / 255.
ROS_OCCUPIED_THRESH, ROS_FREE_THRESH = 0.65, 0.196
#: The KTH floor-plan format (``occ_map.npy``): cell values and resolution.
NPY_WALL, NPY_FREE, NPY_RESOLUTION = 0, 254, 0.1
#: The most cells a floor-plan file may declare (an 8000 x 8000 map): checked before its raster is read.
MAX_MAP_CELLS = 64_000_000

_EIGHT = np.ones((3, 3), dtype=bool)  # 8-connectivity for ndimage.label


@dataclass(frozen=True, eq=False)
class World:
    """A true world: walls, free space and the outside, on a regular grid.

    Attributes:
        occupied: bool [rows, cols], True where a wall is.
        free: bool [rows, cols], cells inside the world that are not walls.
        resolution: metres per cell.
        origin: world (x, y) of cell (0, 0)'s corner.
        name: a label (generator name and seed, or the file's stem).
        start: a free pose with clearance (procedural worlds), else None.
    """

    occupied: np.ndarray = field(repr=False)
    free: np.ndarray = field(repr=False)
    resolution: float
    origin: tuple[float, float] = (0.0, 0.0)
    name: str = "world"
    start: Pose2D | None = None

    def __post_init__(self) -> None:
        occupied, free = np.array(self.occupied, dtype=bool), np.array(self.free, dtype=bool)
        if occupied.ndim != 2 or occupied.size == 0 or free.shape != occupied.shape:
            raise OpereError(f"world {self.name!r}: occupied {occupied.shape} and free {free.shape} must be one non-empty 2D shape")
        if (occupied & free).any():
            raise OpereError(f"world {self.name!r}: {int((occupied & free).sum())} cells are both free and occupied")
        if not self.resolution > 0:
            raise OpereError(f"world {self.name!r}: resolution must be positive, got {self.resolution}")
        occupied.flags.writeable = free.flags.writeable = False
        object.__setattr__(self, "occupied", occupied)
        object.__setattr__(self, "free", free)
        object.__setattr__(self, "resolution", float(self.resolution))
        object.__setattr__(self, "origin", (float(self.origin[0]), float(self.origin[1])))

    # ---- construction -----------------------------------------------------
    @classmethod
    def from_array(
        cls,
        occupied: np.ndarray,
        resolution: float,
        *,
        free: np.ndarray | None = None,
        origin: tuple[float, float] = (0.0, 0.0),
        name: str = "array",
    ) -> World:
        """A world from a wall mask [rows, cols] (row index = y); ``free`` defaults to every other cell."""
        occupied = np.asarray(occupied, dtype=bool)
        return cls(occupied, ~occupied if free is None else free, resolution, origin, name)

    @classmethod
    def from_file(
        cls,
        path: str | PathLike,
        resolution: float | None = None,
        negate: bool | None = None,
        occupied_thresh: float | None = None,
        free_thresh: float | None = None,
        *,
        origin: tuple[float, float] | None = None,
        name: str | None = None,
    ) -> World:
        """A floor plan from a ROS map (PGM/PNG + YAML), a bare image, or a KTH ``.npy``.

        ``path`` is the image, the ``.npy`` or the ROS map YAML. A YAML beside
        the image (same stem, ``.yaml``/``.yml``) supplies ``resolution``,
        ``origin``, ``negate`` and the thresholds; explicit arguments override
        it; otherwise ROS map_server's defaults apply (thresholds 0.65/0.196,
        no negate). Images use map_server's trinary semantics on
        p = (255 - value)/255 (value/255 with ``negate``), value being the mean
        of the RGB channels: p > occupied_thresh is a wall, p < free_thresh
        free, anything else outside. Image row 0 is the top of the map, so rows
        are flipped. ``.npy``: 0 = wall, 254 = free, other values outside, rows
        as stored, resolution 0.1 m by default.

        Raises:
            OpereError: a missing or unreadable file, or no resolution known.
        """
        path = Path(path)
        if not path.is_file():
            raise OpereError("no such map file", path)
        meta = _map_metadata(path)
        image = Path(meta.pop("image")) if "image" in meta else path
        given = {"resolution": resolution, "negate": negate, "occupied_thresh": occupied_thresh, "free_thresh": free_thresh, "origin": origin}
        meta.update({key: value for key, value in given.items() if value is not None})
        if not image.is_file():
            raise OpereError("no such map image", image)
        if image.suffix.lower() == ".npy":
            occupied, free = _read_npy(image)
            meta.setdefault("resolution", NPY_RESOLUTION)
        else:
            occupied, free = _classify(
                _read_image(image),
                bool(meta.get("negate", False)),
                float(meta.get("occupied_thresh", ROS_OCCUPIED_THRESH)),
                float(meta.get("free_thresh", ROS_FREE_THRESH)),
                image,
            )
        if "resolution" not in meta:
            raise OpereError("no resolution known: pass resolution= or put a ROS map YAML beside the image", image)
        return cls(occupied, free, float(meta["resolution"]), tuple(meta.get("origin", (0.0, 0.0)))[:2], name or image.stem)

    # ---- geometry -----------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols)."""
        return self.occupied.shape

    @property
    def size_m(self) -> tuple[float, float]:
        """(width along x, height along y) in metres."""
        return self.shape[1] * self.resolution, self.shape[0] * self.resolution

    def cell_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """int64 (row, col) of the cells holding world points (x, y); may lie outside the grid."""
        col = np.floor((np.asarray(x, dtype=np.float64) - self.origin[0]) / self.resolution).astype(np.int64)
        row = np.floor((np.asarray(y, dtype=np.float64) - self.origin[1]) / self.resolution).astype(np.int64)
        return row, col

    def centre_of(self, row: np.ndarray, col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) of cell centres."""
        return (
            self.origin[0] + (np.asarray(col) + 0.5) * self.resolution,
            self.origin[1] + (np.asarray(row) + 0.5) * self.resolution,
        )

    def inside(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """bool: which cells lie inside the grid."""
        rows, cols = self.shape
        return (row >= 0) & (row < rows) & (col >= 0) & (col < cols)

    def is_free(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """bool: which world points lie in free cells (False outside the grid)."""
        row, col = self.cell_of(x, y)
        ok = self.inside(row, col)
        result = np.zeros(np.shape(ok), dtype=bool)
        result[ok] = self.free[row[ok], col[ok]]
        return result

    def free_cells(self) -> tuple[np.ndarray, np.ndarray]:
        """int64 (rows [F], cols [F]) of every free cell."""
        return np.nonzero(self.free)

    @cached_property
    def clearance(self) -> np.ndarray:
        """float64 [rows, cols], read-only: metres from each free cell's centre to the nearest point
        of a non-free cell, 0 elsewhere.

        A lower bound (the nearest non-free cell centre's distance less half a
        cell diagonal), at most 0.21 cells under the exact value; the grid's
        outside counts as non-free.
        """
        centre_distance = ndimage.distance_transform_edt(np.pad(self.free, 1))[1:-1, 1:-1]
        clearance = np.maximum(centre_distance - np.sqrt(0.5), 0.0) * self.resolution * self.free
        clearance.flags.writeable = False
        return clearance

    def navigable(self, radius_m: float = 0.0) -> np.ndarray:
        """bool [rows, cols]: free cells whose centre has ≥ ``radius_m`` :attr:`clearance` (free space eroded by a robot)."""
        return self.free & (self.clearance >= radius_m) if radius_m > 0 else self.free

    def reachable_from(self, x: float, y: float, radius_m: float = 0.0) -> np.ndarray:
        """bool [rows, cols]: navigable cells 8-connected to the cell of (x, y) (all False if it is not navigable)."""
        mask = self.navigable(radius_m)
        row, col = self.cell_of(x, y)
        if not (self.inside(row, col) and mask[row, col]):
            return np.zeros(self.shape, dtype=bool)
        labels, _ = ndimage.label(mask, structure=_EIGHT)
        return labels == labels[row, col]

    def random_free_pose(self, rng: np.random.Generator, radius_m: float = 0.0) -> Pose2D:
        """A uniformly drawn navigable cell's centre and a uniform yaw in [-π, π)."""
        rows, cols = np.nonzero(self.navigable(radius_m))
        if len(rows) == 0:
            raise OpereError(f"world {self.name!r}: no free cell has {radius_m} m clearance")
        pick = rng.integers(len(rows))
        x, y = self.centre_of(rows[pick], cols[pick])
        return Pose2D(0.0, float(x), float(y), float(rng.uniform(-np.pi, np.pi)), frame_id="map")

    def random_start_pose(self, rng: np.random.Generator, radius_m: float = 0.0) -> Pose2D:
        """A start to explore from: :meth:`random_free_pose` drawn again from ``rng`` until it lies in the largest
        8-connected navigable region, so a robot never starts shut in a speck of free space or a room behind a
        closed door of a floor plan, with nothing to explore (no frontier, no candidate); a first draw that lies
        there is returned as it is. Uniform over that region."""
        labels, _ = ndimage.label(self.navigable(radius_m), structure=_EIGHT)
        largest = int(np.argmax(np.bincount(labels.ravel())[1:])) + 1 if labels.any() else 0
        while True:
            pose = self.random_free_pose(rng, radius_m)
            if labels[self.cell_of(pose.x, pose.y)] == largest:
                return pose


# ---- files ------------------------------------------------------------------
def _map_metadata(path: Path) -> dict[str, Any]:
    """The ROS map YAML's fields for ``path`` (itself a YAML, or an image with one beside it); {} if none.

    ``image`` comes back as an absolute path when ``path`` is the YAML.
    """
    if path.suffix.lower() in (".yaml", ".yml"):
        meta = _read_yaml(path)
        if "image" not in meta:
            raise OpereError("map YAML has no 'image' field", path)
        named = Path(str(meta["image"]))
        if named.is_absolute():
            raise OpereError(f"map YAML names an absolute image path {named}: name it relative to the YAML's folder", path)
        meta["image"] = path.parent / named
        if not meta["image"].is_file():
            raise OpereError(f"no such map image {named} beside the YAML (looked for {meta['image']})", path)
        return meta
    for suffix in (".yaml", ".yml"):
        beside = path.with_suffix(suffix)
        if beside.is_file():
            meta = _read_yaml(beside)
            meta.pop("image", None)
            return meta
    return {}


def _read_yaml(path: Path) -> dict[str, Any]:
    """A ROS map YAML's fields, checked: origin (x, y, yaw=0), trinary or scale mode."""
    import yaml

    try:
        meta = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as error:
        raise OpereError(f"unreadable map YAML: {error}", path) from error
    if not isinstance(meta, dict):
        raise OpereError("map YAML is not a mapping of fields", path)
    if "origin" in meta:
        origin = meta["origin"]
        if not (isinstance(origin, (list, tuple)) and len(origin) in (2, 3)):
            raise OpereError(f"map YAML origin must be [x, y, yaw], got {origin!r}", path)
        if len(origin) == 3 and float(origin[2]) != 0.0:
            raise OpereError(f"rotated map origins are not supported (yaw = {origin[2]})", path)
        meta["origin"] = (float(origin[0]), float(origin[1]))
    for key in ("resolution", "negate", "occupied_thresh", "free_thresh"):
        if key in meta and not isinstance(meta[key], (int, float)):
            raise OpereError(f"map YAML {key} must be a number, got {meta[key]!r}", path)
    if "resolution" in meta and not (0 < meta["resolution"] < float("inf")):
        raise OpereError(f"map YAML resolution must be a positive number of metres per cell, got {meta['resolution']!r}", path)
    if "origin" in meta and not np.isfinite(meta["origin"]).all():
        raise OpereError(f"map YAML origin must be finite, got {list(meta['origin'])}", path)
    if meta.get("mode", "trinary") not in ("trinary", "scale"):
        raise OpereError(f"map YAML mode {meta['mode']!r} is not supported (trinary or scale)", path)
    return meta


_PGM_TOKEN = re.compile(rb"(?:\s|#[^\r\n]*)*(\d+)")


def _read_pgm(path: Path) -> np.ndarray:
    """float64 [H, W] grey values scaled to 0..255 from a binary (P5) or plain (P2) PGM, row 0 at the top.

    The header is read and its size checked before the raster, which is read only as far as it declares
    (a plain PGM's values: at most 64 characters each, separators and comments included)."""
    with open(path, "rb") as file:
        data = file.read(1 << 16)
        if data[:2] not in (b"P5", b"P2"):
            raise OpereError(f"not a PGM (P5 or P2) image: starts with {data[:2]!r}", path)
        header, pos = [], 2
        for _ in range(3):
            match = _PGM_TOKEN.match(data, pos)
            if match is None:
                raise OpereError("PGM header is incomplete (width, height, maxval)", path)
            header.append(int(match.group(1)))
            pos = match.end()
        width, height, maxval = header
        if not 0 < maxval < 65536 or width == 0 or height == 0:
            raise OpereError(f"PGM header is invalid: {width}×{height}, maxval {maxval}", path)
        _check_cells(width, height, path)
        dtype = np.dtype(">u2") if maxval > 255 else np.dtype(np.uint8)
        wanted = pos + 1 + width * height * (dtype.itemsize if data[:2] == b"P5" else 64)
        data += file.read(max(0, wanted - len(data)))
    if data[:2] == b"P5":
        raster = data[pos + 1 : pos + 1 + width * height * dtype.itemsize]
        values = np.frombuffer(raster, dtype=dtype)
    else:
        values = np.array(re.sub(rb"#[^\r\n]*", b"", data[pos:]).split()[: width * height], dtype=np.int64)
    if values.size != width * height:
        raise OpereError(f"PGM raster is truncated: {values.size} of {width}×{height} values", path)
    return values.reshape(height, width).astype(np.float64) * (255.0 / maxval)


def _read_image(path: Path) -> np.ndarray:
    """float64 [H, W]: a map image's grey values 0..255 (the mean of RGB, as map_server), row 0 at the top."""
    if path.suffix.lower() == ".pgm":
        return _read_pgm(path)
    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # the size is checked here
            picture = Image.open(path)
    except Image.DecompressionBombError as error:
        raise OpereError(f"map image over the {MAX_MAP_CELLS}-cell limit ({error})", path) from None
    except (OSError, ValueError, UnidentifiedImageError) as error:
        raise OpereError(f"unreadable map image: {error}", path) from error
    try:
        with picture:
            _check_cells(*picture.size, path)
            if picture.mode == "I;16":
                return np.asarray(picture, dtype=np.float64) / 257.0
            rgb = np.asarray(picture.convert("RGB"), dtype=np.float64)
    except (OSError, ValueError, UnidentifiedImageError) as error:
        raise OpereError(f"unreadable map image: {error}", path) from error
    return rgb.mean(axis=2)


def _check_cells(width: int, height: int, path: Path) -> None:
    """OpereError for a floor plan declaring more than :data:`MAX_MAP_CELLS` cells."""
    if width * height > MAX_MAP_CELLS:
        raise OpereError(f"map of {width}×{height} cells, over the {MAX_MAP_CELLS}-cell limit", path)


def _classify(grey: np.ndarray, negate: bool, occupied_thresh: float, free_thresh: float, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(occupied, free) bool [rows, cols] from grey values [H, W] (row 0 at the top) by map_server's trinary rule."""
    if not 0.0 <= free_thresh <= occupied_thresh <= 1.0:
        raise OpereError(f"thresholds must satisfy 0 ≤ free_thresh ≤ occupied_thresh ≤ 1, got {free_thresh}, {occupied_thresh}", path)
    p = np.flipud(grey / 255.0 if negate else (255.0 - grey) / 255.0)
    return p > occupied_thresh, p < free_thresh


def _read_npy(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(occupied, free) bool [rows, cols] from a KTH ``occ_map.npy`` (0 wall, 254 free, rows as stored)."""
    try:
        grid = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise OpereError(f"unreadable .npy map: {error}", path) from error
    if grid.ndim != 2 or grid.size == 0:
        raise OpereError(f".npy map must be a non-empty 2D array, got shape {grid.shape}", path)
    return grid == NPY_WALL, grid == NPY_FREE


# ---- procedural worlds ----------------------------------------------------------
def _cells(metres: float, resolution: float) -> int:
    """A length in whole cells (at least 1)."""
    return max(1, int(round(metres / resolution)))


def _finish(free: np.ndarray, resolution: float, name: str, rng: np.random.Generator) -> World:
    """The world of a generated free mask: wall border, largest 8-connected component, a start pose."""
    free = free.copy()
    free[[0, -1], :] = False
    free[:, [0, -1]] = False
    labels, count = ndimage.label(free, structure=_EIGHT)
    if count > 1:
        free = labels == 1 + np.argmax(np.bincount(labels.ravel())[1:])
    world = World(~free, free, resolution, (0.0, 0.0), name)
    return dataclasses.replace(world, start=world.random_free_pose(rng, START_CLEARANCE_M))


def _rough(free: np.ndarray, rng: np.random.Generator, amount: float, size: int) -> np.ndarray:
    """Free space with irregular walls: noise added, then a local majority vote over size×size cells."""
    noisy = free.astype(np.float64) + amount * rng.uniform(-1.0, 1.0, free.shape)
    return ndimage.uniform_filter(noisy, size=size, mode="constant") > 0.5


def corridor(seed: int = 0, *, length_m: float = 60.0, corridors: int = 3, resolution: float = 0.1) -> World:
    """An office floor: ``corridors`` parallel corridors along x, each lined on both
    sides by rooms with a door, joined by two cross corridors.

    About ``length_m`` × (13–17 m per corridor), walls 0.2 m thick, doors 1 m wide.
    """
    rng = np.random.default_rng(seed)
    c = partial(_cells, resolution=resolution)
    wall, door = c(0.2), c(1.0)
    cols = c(length_m) + 2 * wall
    bands: list[tuple[int, int, int]] = []  # (first row, last row + 1, door side: +1 up, -1 down)
    lanes: list[tuple[int, int]] = []
    y = wall
    for _ in range(corridors):
        below, width, above = c(rng.uniform(4.0, 7.0)), c(rng.uniform(1.8, 2.6)), c(rng.uniform(4.0, 7.0))
        bands.append((y, y + below, +1))
        lanes.append((y + below + wall, y + below + wall + width))
        bands.append((lanes[-1][1] + wall, lanes[-1][1] + wall + above, -1))
        y = bands[-1][1] + wall
    free = np.zeros((y, cols), dtype=bool)
    for r0, r1 in lanes:
        free[r0:r1, wall:-wall] = True
    for r0, r1, side in bands:
        _add_rooms(free, rng, r0, r1, side, wall, door, c(3.0), c(7.0))
    for x in rng.choice(np.arange(wall, cols - wall - c(2.0)), size=2, replace=False):
        free[lanes[0][0] : lanes[-1][1], x : x + c(2.0)] = True
    return _finish(free, resolution, f"corridor-{seed}", rng)


def _add_rooms(free: np.ndarray, rng: np.random.Generator, r0: int, r1: int, side: int, wall: int, door: int, narrow: int, wide: int) -> None:
    """Carve a band of rooms (rows r0:r1) split by walls, each with a door towards its corridor (side ±1)
    and, at random, a second door into the next room."""
    x = wall
    door_rows = slice(r1, r1 + wall) if side > 0 else slice(r0 - wall, r0)
    while x + narrow <= free.shape[1] - wall:
        end = min(x + int(rng.integers(narrow, wide + 1)), free.shape[1] - wall)
        if free.shape[1] - wall - end < narrow:
            end = free.shape[1] - wall
        free[r0:r1, x:end] = True
        at = int(rng.integers(x + wall, max(x + wall + 1, end - wall - door)))
        free[door_rows, at : at + door] = True
        if end < free.shape[1] - wall and rng.random() < 0.3:
            at = int(rng.integers(r0 + wall, max(r0 + wall + 1, r1 - wall - door)))
            free[at : at + door, end : end + wall] = True
        x = end + wall


def room(seed: int = 0, *, size_m: tuple[float, float] = (50.0, 40.0), resolution: float = 0.1) -> World:
    """A large open hall: a regular grid of 0.6 m columns, 40–60 clutter boxes (tables,
    shelves, crates) and a few partition walls."""
    rng = np.random.default_rng(seed)
    c = partial(_cells, resolution=resolution)
    rows, cols = c(size_m[1]), c(size_m[0])
    free = np.ones((rows, cols), dtype=bool)
    free[: c(0.3)] = free[-c(0.3) :] = False
    free[:, : c(0.3)] = free[:, -c(0.3) :] = False
    column, pitch = c(0.6), c(rng.uniform(6.0, 9.0))
    for r in range(pitch, rows - column, pitch):
        for q in range(pitch, cols - column, pitch):
            free[r : r + column, q : q + column] = False
    for _ in range(int(rng.integers(40, 61))):
        h, w = c(rng.uniform(0.4, 1.5)), c(rng.uniform(0.4, 2.5))
        if rng.random() < 0.5:
            h, w = w, h
        r, q = int(rng.integers(0, rows - h)), int(rng.integers(0, cols - w))
        free[r : r + h, q : q + w] = False
    for _ in range(int(rng.integers(3, 6))):
        length, thick = c(rng.uniform(3.0, 10.0)), c(0.2)
        h, w = (length, thick) if rng.random() < 0.5 else (thick, length)
        r, q = int(rng.integers(0, rows - h)), int(rng.integers(0, cols - w))
        free[r : r + h, q : q + w] = False
    return _finish(free, resolution, f"room-{seed}", rng)


def mine(seed: int = 0, *, size_m: tuple[float, float] = (60.0, 60.0), resolution: float = 0.1, collapsed: float = 0.12) -> World:
    """A room-and-pillar mine: a grid of 5–7 m square pillars between 3.5–5 m tunnels,
    rough rock walls, and a fraction ``collapsed`` of the gaps between neighbouring
    pillars filled by rubble."""
    rng = np.random.default_rng(seed)
    c = partial(_cells, resolution=resolution)
    rows, cols = c(size_m[1]), c(size_m[0])
    pillar, tunnel = c(rng.uniform(5.0, 7.0)), c(rng.uniform(3.5, 5.0))
    free = np.zeros((rows, cols), dtype=bool)
    free[c(1.0) : -c(1.0), c(1.0) : -c(1.0)] = True
    starts_r = np.arange(c(1.0) + tunnel, rows - c(1.0) - pillar - tunnel // 2, pillar + tunnel)
    starts_c = np.arange(c(1.0) + tunnel, cols - c(1.0) - pillar - tunnel // 2, pillar + tunnel)
    jitter = c(0.5)
    boxes = {}
    for i, r in enumerate(starts_r):
        for j, q in enumerate(starts_c):
            r0, q0, r1, q1 = np.array([r, q, r + pillar, q + pillar]) + rng.integers(-jitter, jitter + 1, size=4)
            boxes[i, j] = (r0, r1, q0, q1)
            free[r0:r1, q0:q1] = False
    for (i, j), (r0, r1, q0, q1) in boxes.items():
        if (i, j + 1) in boxes and rng.random() < collapsed:  # rubble across the tunnel to the right
            free[max(r0, boxes[i, j + 1][0]) : min(r1, boxes[i, j + 1][1]), q1 : boxes[i, j + 1][2]] = False
        if (i + 1, j) in boxes and rng.random() < collapsed:  # rubble across the tunnel above
            free[r1 : boxes[i + 1, j][0], max(q0, boxes[i + 1, j][2]) : min(q1, boxes[i + 1, j][3])] = False
    return _finish(_rough(free, rng, 0.9, c(0.7)), resolution, f"mine-{seed}", rng)


def cave(seed: int = 0, *, size_m: tuple[float, float] = (60.0, 60.0), resolution: float = 0.1, fill: float = 0.48, coarse_m: float = 0.5) -> World:
    """Narrow irregular cave passages: a cellular automaton (4–5 rule) on ``coarse_m`` cells
    from ``fill`` random rock, smoothly up-sampled, slits under 0.6 m closed, and only the
    largest connected passage system kept."""
    rng = np.random.default_rng(seed)
    shape = (_cells(size_m[1], coarse_m), _cells(size_m[0], coarse_m))
    rock = rng.random(shape) < fill
    for _ in range(5):
        rock = ndimage.uniform_filter(np.pad(rock, 1, constant_values=True).astype(np.float64), size=3)[1:-1, 1:-1] * 9 > 4.5
    smooth = ndimage.zoom(np.pad(rock, 1, constant_values=True).astype(np.float64), coarse_m / resolution, order=1, grid_mode=True, mode="nearest")
    margin = _cells(coarse_m, resolution)
    free = _rough(smooth[margin:-margin, margin:-margin] < 0.5, rng, 0.6, _cells(0.5, resolution))
    disc = _disc(_cells(0.3, resolution))
    return _finish(ndimage.binary_opening(free, structure=disc), resolution, f"cave-{seed}", rng)


def _disc(radius: int) -> np.ndarray:
    """bool [2r+1, 2r+1]: a disc of radius r cells."""
    r = np.arange(-radius, radius + 1)
    return np.hypot(r[:, None], r[None, :]) <= radius


#: The procedural world generators, by name.
GENERATORS: dict[str, Callable[..., World]] = {"corridor": corridor, "room": room, "mine": mine, "cave": cave}


def make_world(name_or_path: str | PathLike, seed: int = 0, **options: Any) -> World:
    """A procedural world by name ("corridor", "room", "mine", "cave") or a floor plan from a file.

    ``options`` go to the generator or to :meth:`World.from_file`.
    """
    if str(name_or_path) in GENERATORS:
        return GENERATORS[str(name_or_path)](seed, **options)
    path = Path(name_or_path)
    if not path.exists():
        raise OpereError(f"not a world name ({', '.join(GENERATORS)}) nor an existing file", path)
    return World.from_file(path, **options)
