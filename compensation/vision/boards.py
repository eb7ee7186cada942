"""Fiducial targets fixed in the cell: AprilTag 36h11 grids and a ChArUco board.

Board frame (the one of OpenCV's ``GridBoard``): origin at the outer top-left corner of
the black square of the first tag, x along a row of tags, y down the columns, z = x cross y
pointing INTO the board. The printed side faces -z: a camera whose axes are aligned with
the board's and that sits at z < 0 sees the board upright, unmirrored. Tag corners come in
OpenCV's aruco order (top-left, top-right, bottom-right, bottom-left as printed), and a tag's
size is the side of its black square (the 8 x 8 cells of 36h11 with its one-bit border).
Tag ids run row by row from ``first_id``.

Every target renders its texture exactly: the spacing between tags and the quiet zone
around the grid are whole numbers of tag cells (tag_size / 8), so at an integer number
of texels per cell every edge of the printed pattern falls on a texel boundary and the
rendered geometry is the true geometry, at every level of the renderer's texture pyramid.

Files carry their units: ``tag_size_mm``, ``xyz_mm``, ``rpy_deg`` (``_m`` and ``_rad``
are accepted too).

Printed calibration targets described the way Kalibr describes them (``target_from_dict``,
a target YAML with ``target_type``: aprilgrid, checkerboard or charuco) are here too:
``AprilGrid`` (Kalibr's grid: its own frame, 2-bit tag border and a gap that is any
fraction of the tag), ``Checkerboard`` and the ChArUco board. Each target names its
points in its own order (``target_order``): a tag corner ``corner`` 0-3 of a file of
detections is the target's, the detector's (aruco's) is converted where files are read.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import cv2
import numpy as np

from robots.schema import Fields
from robots.transforms import transform_to_xyz_rpy, xyz_rpy_to_transform

FAMILY = "tag36h11"
_DICTIONARY_ID = cv2.aruco.DICT_APRILTAG_36h11
_CELLS = 8  # 6 x 6 data bits plus the one-bit black border, per side


def dictionary() -> cv2.aruco.Dictionary:
    """OpenCV's AprilTag 36h11 dictionary (587 tags)."""
    return cv2.aruco.getPredefinedDictionary(_DICTIONARY_ID)


def _n_tags_in_family() -> int:
    return int(dictionary().bytesList.shape[0])


def _whole_cells(value: float, cell: float, what: str) -> int:
    n = value / cell
    if n < -1e-9 or abs(n - round(n)) > 1e-6:
        raise ValueError(f"{what} = {value * 1e3:g} mm is not a whole number of tag cells "
                         f"({cell * 1e3:g} mm = tag size / 8)")
    return int(round(n))


def _pose(T) -> np.ndarray:
    T = np.array(np.eye(4) if T is None else T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_board must be 4 x 4, got {T.shape}")
    return T


class _TagGrid:
    """What every grid of tags shares: ids row by row from first_id, corners in the world
    frame and by id (``corners_board`` is each grid's own)."""

    @property
    def n_tags(self) -> int:
        return self.cols * self.rows

    @property
    def ids(self) -> np.ndarray:
        return np.arange(self.first_id, self.first_id + self.n_tags)

    def corners_world(self) -> np.ndarray:
        """(n_tags, 4, 3) tag corners in the world frame."""
        P = self.corners_board()
        return P @ self.T_world_board[:3, :3].T + self.T_world_board[:3, 3]

    def corners_by_id(self, frame: str = "world") -> dict[int, np.ndarray]:
        P = self.corners_world() if frame == "world" else self.corners_board()
        return {int(i): P[k] for k, i in enumerate(self.ids)}


@dataclass
class TagBoard(_TagGrid):
    """A grid of AprilTag 36h11 tags (default 6 x 4 tags of 40 mm, 10 mm apart)."""

    cols: int = 6
    rows: int = 4
    tag_size: float = 0.040          # m, side of the black square
    spacing: float = 0.010           # m, white gap between neighbouring tags
    margin: float = 0.010            # m, white quiet zone around the grid
    first_id: int = 0
    T_world_board: np.ndarray = field(default_factory=lambda: np.eye(4))
    name: str = "board"

    def __post_init__(self):
        self.T_world_board = _pose(self.T_world_board)
        if self.cols < 1 or self.rows < 1 or self.tag_size <= 0:
            raise ValueError(f"board {self.name}: needs cols, rows >= 1 and a positive tag size")
        self._spacing_cells = _whole_cells(self.spacing, self.cell_size, f"board {self.name}: spacing")
        self._margin_cells = _whole_cells(self.margin, self.cell_size, f"board {self.name}: margin")
        last = self.first_id + self.n_tags - 1
        if self.first_id < 0 or last >= _n_tags_in_family():
            raise ValueError(f"board {self.name}: tag ids {self.first_id}..{last} are outside "
                             f"{FAMILY} (0..{_n_tags_in_family() - 1})")

    # geometry -----------------------------------------------------------------------
    @property
    def cell_size(self) -> float:
        return self.tag_size / _CELLS

    @property
    def pitch(self) -> float:
        return self.tag_size + self.spacing

    @property
    def grid_size(self) -> tuple[float, float]:
        """Width and height of the tag grid (outer black edges), m."""
        return (self.cols * self.tag_size + (self.cols - 1) * self.spacing,
                self.rows * self.tag_size + (self.rows - 1) * self.spacing)

    def extent_board(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) of the printed sheet (grid plus quiet zone), board frame."""
        w, h = self.grid_size
        return (-self.margin, -self.margin, w + self.margin, h + self.margin)

    def corners_board(self) -> np.ndarray:
        """(n_tags, 4, 3) tag corners in the board frame, aruco order, ids row by row."""
        r, c = np.divmod(np.arange(self.n_tags), self.cols)
        x0, y0 = c * self.pitch, r * self.pitch
        s = self.tag_size
        dx = np.array([0.0, s, s, 0.0])
        dy = np.array([0.0, 0.0, s, s])
        out = np.zeros((self.n_tags, 4, 3))
        out[..., 0] = x0[:, None] + dx
        out[..., 1] = y0[:, None] + dy
        return out

    border_bits = 1                  # the tags' black border, in cells (36h11 as OpenCV draws it)
    # target corner c of a tag is the detector's (aruco's) corner TARGET_TO_DETECTOR[c]: the same here
    target_to_detector = (0, 1, 2, 3)

    def opencv_board(self) -> cv2.aruco.GridBoard:
        """The same grid as an OpenCV GridBoard (same frame, corner order and ids)."""
        return cv2.aruco.GridBoard((self.cols, self.rows), self.tag_size, self.spacing,
                                   dictionary(), self.ids.astype(np.int32))

    # texture ------------------------------------------------------------------------
    @property
    def texture_quantum(self) -> float:
        """Texel alignment unit, m: the texture is exact at an integer texel count per quantum."""
        return self.cell_size

    def texture(self, texels_per_quantum: int) -> np.ndarray:
        """The printed sheet as uint8 (0 black, 255 white), covering ``extent_board()``.

        Texel (i, j) (row, column) covers board x in x0 + [j, j+1] / px_per_m, with
        px_per_m = texels_per_quantum / cell_size.
        """
        c = int(texels_per_quantum)
        if c < 1:
            raise ValueError("texels_per_quantum must be >= 1")
        m, g = self._margin_cells, self._spacing_cells
        width_cells = 2 * m + self.cols * _CELLS + (self.cols - 1) * g
        height_cells = 2 * m + self.rows * _CELLS + (self.rows - 1) * g
        img = np.full((height_cells * c, width_cells * c), 255, np.uint8)
        d = dictionary()
        side = _CELLS * c
        for k, tag_id in enumerate(self.ids):
            r, col = divmod(k, self.cols)
            top = (m + r * (_CELLS + g)) * c
            left = (m + col * (_CELLS + g)) * c
            img[top:top + side, left:left + side] = cv2.aruco.generateImageMarker(d, int(tag_id), side, borderBits=1)
        return img


@dataclass
class CharucoTarget:
    """A ChArUco board (chessboard with 36h11 tags in the white squares) for intrinsics.

    Frame: OpenCV's CharucoBoard (origin at the outer top-left corner of the chessboard,
    x along rows, y down, z into the board); chessboard corners from ``corners_board()``.
    """

    squares_x: int = 9
    squares_y: int = 7
    square_size: float = 0.030
    marker_size: float = 0.022
    margin: float = 0.030            # white quiet zone, a whole number of squares
    first_id: int = 0
    T_world_board: np.ndarray = field(default_factory=lambda: np.eye(4))
    name: str = "charuco"

    def __post_init__(self):
        self.T_world_board = _pose(self.T_world_board)
        if not 0 < self.marker_size < self.square_size:
            raise ValueError(f"board {self.name}: marker size must be between 0 and the square size")
        self._margin_squares = _whole_cells(self.margin, self.square_size, f"board {self.name}: margin")

    @property
    def n_markers(self) -> int:
        return (self.squares_x * self.squares_y) // 2

    def opencv_board(self) -> cv2.aruco.CharucoBoard:
        ids = np.arange(self.first_id, self.first_id + self.n_markers, dtype=np.int32)
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_size,
                                      self.marker_size, dictionary(), ids)

    def corners_board(self) -> np.ndarray:
        """(n, 3) inner chessboard corners in the board frame, OpenCV's order and ids."""
        return np.asarray(self.opencv_board().getChessboardCorners(), dtype=float).reshape(-1, 3)

    def corners_world(self) -> np.ndarray:
        P = self.corners_board()
        return P @ self.T_world_board[:3, :3].T + self.T_world_board[:3, 3]

    def extent_board(self) -> tuple[float, float, float, float]:
        m = self.margin
        return (-m, -m, self.squares_x * self.square_size + m, self.squares_y * self.square_size + m)

    @property
    def texture_quantum(self) -> float:
        return self.square_size

    def texture(self, texels_per_quantum: int) -> np.ndarray:
        c = int(texels_per_quantum)
        board_img = self.opencv_board().generateImage((self.squares_x * c, self.squares_y * c), marginSize=0, borderBits=1)
        m = self._margin_squares * c
        return cv2.copyMakeBorder(board_img, m, m, m, m, cv2.BORDER_CONSTANT, value=255)


class TargetError(ValueError):
    """A target description that cannot be used: the message names the file and the field."""


# Kalibr's AprilGrid, corner c of a tag in Kalibr's order (0 bottom-left, 1 bottom-right,
# 2 top-right, 3 top-left, in the grid frame: x right, y up) is aruco's corner
# _KALIBR_TO_ARUCO[c] of the detected tag (aruco: top-left, top-right, bottom-right,
# bottom-left of the tag as its code is read). Found on the real images of
# ../shared/data/yac-mocap by a homography per image: 1.1-1.6 px RMS for this mapping,
# over 20 px for every other one (tests/test_real_images.py checks it).
_KALIBR_TO_ARUCO = (1, 0, 3, 2)


@dataclass
class AprilGrid(_TagGrid):
    """Kalibr's AprilGrid: rows x cols tag36h11 tags with a 2-bit black border, tag k at
    row k // cols, column k % cols counted from the bottom-left, the gap between tags
    ``tag_spacing`` x ``tag_size`` (any fraction), so the pitch is tag_size (1 + tag_spacing).

    Frame (Kalibr's): origin at the bottom-left outer corner of tag 0's black square, x to
    the right along a row, y up the columns, z = x cross y out of the printed side (a camera
    sees the grid from z > 0). ``corners_board`` gives each tag's corners in the detector's
    (aruco) order, like TagBoard, so every estimator takes either; ``target_order`` are
    Kalibr's (0 bottom-left, 1 bottom-right, 2 top-right, 3 top-left)."""

    rows: int = 6
    cols: int = 6
    tag_size: float = 0.088          # m, side of the black square
    tag_spacing: float = 0.3         # gap / tag size
    border_bits: int = 2
    first_id: int = 0
    T_world_board: np.ndarray = field(default_factory=lambda: np.eye(4))
    name: str = "aprilgrid"

    target_to_detector = _KALIBR_TO_ARUCO

    def __post_init__(self):
        self.T_world_board = _pose(self.T_world_board)
        if self.cols < 1 or self.rows < 1 or self.tag_size <= 0 or self.tag_spacing < 0:
            raise ValueError(f"target {self.name}: needs rows, cols >= 1, a positive tag size and a spacing >= 0")
        if self.border_bits < 1:
            raise ValueError(f"target {self.name}: border_bits must be at least 1")
        last = self.first_id + self.n_tags - 1
        if self.first_id < 0 or last >= _n_tags_in_family():
            raise ValueError(f"target {self.name}: tag ids {self.first_id}..{last} are outside "
                             f"{FAMILY} (0..{_n_tags_in_family() - 1})")

    @property
    def pitch(self) -> float:
        return self.tag_size * (1.0 + self.tag_spacing)

    @property
    def cells(self) -> int:
        """Cells across a tag's black square: 6 data bits plus the border on both sides."""
        return 6 + 2 * self.border_bits

    def target_corners_board(self) -> np.ndarray:
        """(n_tags, 4, 3) tag corners in Kalibr's order (bottom-left, bottom-right, top-right, top-left)."""
        r, c = np.divmod(np.arange(self.n_tags), self.cols)
        x0, y0 = c * self.pitch, r * self.pitch
        s = self.tag_size
        out = np.zeros((self.n_tags, 4, 3))
        out[..., 0] = x0[:, None] + np.array([0.0, s, s, 0.0])
        out[..., 1] = y0[:, None] + np.array([0.0, 0.0, s, s])
        return out

    def corners_board(self) -> np.ndarray:
        """(n_tags, 4, 3) tag corners in the detector's (aruco) order, ids row by row."""
        out = np.empty((self.n_tags, 4, 3))
        out[:, list(self.target_to_detector)] = self.target_corners_board()
        return out


@dataclass
class Checkerboard:
    """A chessboard of target_rows x target_cols inner corners (Kalibr's checkerboard),
    rows ``row_spacing`` apart and columns ``col_spacing`` apart. Frame: origin at the
    first inner corner OpenCV's findChessboardCornersSB returns, x along a row of corners,
    y down the rows, z into the board; point r * cols + c is row r, column c. The pattern
    is symmetric under a half turn when both counts are even or both odd: the detector
    then picks one of the two numberings itself."""

    target_rows: int = 6
    target_cols: int = 7
    row_spacing: float = 0.06        # m
    col_spacing: float = 0.06        # m
    T_world_board: np.ndarray = field(default_factory=lambda: np.eye(4))
    name: str = "checkerboard"

    def __post_init__(self):
        self.T_world_board = _pose(self.T_world_board)
        if self.target_rows < 2 or self.target_cols < 2 or self.row_spacing <= 0 or self.col_spacing <= 0:
            raise ValueError(f"target {self.name}: needs at least 2 x 2 inner corners and positive spacings")

    @property
    def n_points(self) -> int:
        return self.target_rows * self.target_cols

    def corners_board(self) -> np.ndarray:
        """(n, 3) inner corners in the board frame, row by row."""
        r, c = np.divmod(np.arange(self.n_points), self.target_cols)
        return np.stack([c * self.col_spacing, r * self.row_spacing, np.zeros(self.n_points)], axis=1)


def target_kind(target) -> str:
    """'tags' (four corners a tag: TagBoard, AprilGrid), 'charuco' or 'checkerboard'."""
    if isinstance(target, CharucoTarget):
        return "charuco"
    if isinstance(target, Checkerboard):
        return "checkerboard"
    if isinstance(target, (TagBoard, AprilGrid)):
        return "tags"
    raise TypeError(f"not a target: {type(target).__name__}")


# Kalibr's camelCase field names and the snake_case spelling some tools (yac) write
_TARGET_FIELDS = {
    "aprilgrid": {"tagRows": "rows", "tagCols": "cols", "tagSize": "tag_size", "tagSpacing": "tag_spacing"},
    "checkerboard": {"targetRows": "target_rows", "targetCols": "target_cols",
                     "rowSpacingMeters": "row_spacing", "colSpacingMeters": "col_spacing"},
    "charuco": {"squaresX": "squares_x", "squaresY": "squares_y", "squareSize": "square_size",
                "markerSize": "marker_size"},
}
_TARGET_OPTIONAL = {"aprilgrid": {"borderBits": "border_bits", "firstId": "first_id"},
                    "checkerboard": {}, "charuco": {"firstId": "first_id"}}
_INTEGER = {"rows", "cols", "border_bits", "first_id", "target_rows", "target_cols", "squares_x", "squares_y"}


def _snake(name: str) -> str:
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower().replace("_meters", "")


def target_from_dict(d, origin: str = "target"):
    """A calibration target from Kalibr's target YAML fields (``target_type`` aprilgrid:
    tagRows, tagCols, tagSize (m), tagSpacing (gap / tag size); checkerboard: targetRows,
    targetCols (inner corners), rowSpacingMeters, colSpacingMeters; charuco: squaresX,
    squaresY, squareSize, markerSize (m)), each also in snake_case (tag_rows, ...). A
    document whose target sits under ``calib_target`` (yac's calibration files) is read
    from there. Errors name ``origin`` and the field, in one line (TargetError)."""
    f = Fields(origin, TargetError)
    where = ""
    if isinstance(d, dict) and "target_type" not in d and isinstance(d.get("calib_target"), dict):
        d, where = d["calib_target"], "calib_target."
    if not isinstance(d, dict):
        f.fail(where.rstrip(".") or "document", "expected a mapping with a target_type")
    kind = d.get("target_type")
    if kind not in _TARGET_FIELDS:
        f.fail(f"{where}target_type", f"expected one of {', '.join(_TARGET_FIELDS)}, got {kind!r}")
    names = {**_TARGET_FIELDS[kind], **_TARGET_OPTIONAL[kind]}
    aliases = {**names, **{_snake(k): v for k, v in names.items()},
               **{re.sub(r"(?<!^)(?=[A-Z])", "_", k).lower(): v for k, v in names.items()}}
    f.mapping(d, where.rstrip("."), list(aliases) + ["target_type", "name"])
    values: dict = {}
    for key, value in d.items():
        if key in ("target_type", "name"):
            continue
        attr = aliases[key]
        if attr in values:
            f.fail(f"{where}{key}", f"given twice (as {key} and in the other spelling)")
        values[attr] = f.number(value, f"{where}{key}", integer=attr in _INTEGER,
                                positive=attr not in ("tag_spacing", "first_id"), minimum=0)
    for key, attr in _TARGET_FIELDS[kind].items():
        if attr not in values:
            f.fail(f"{where}{key}", f"missing (or {_snake(key)})")
    name = str(d.get("name", kind))
    cls = {"aprilgrid": AprilGrid, "checkerboard": Checkerboard, "charuco": CharucoTarget}[kind]
    if kind == "charuco":
        values["margin"] = 0.0
    try:
        return cls(name=name, **values)
    except ValueError as exc:
        f.fail(where.rstrip(".") or "target", str(exc))


def target_to_dict(target) -> dict:
    """Kalibr's fields of a target (what ``target_from_dict`` reads)."""
    if isinstance(target, AprilGrid):
        return {"target_type": "aprilgrid", "tagRows": target.rows, "tagCols": target.cols,
                "tagSize": target.tag_size, "tagSpacing": target.tag_spacing, "borderBits": target.border_bits,
                "firstId": target.first_id, "name": target.name}
    if isinstance(target, Checkerboard):
        return {"target_type": "checkerboard", "targetRows": target.target_rows, "targetCols": target.target_cols,
                "rowSpacingMeters": target.row_spacing, "colSpacingMeters": target.col_spacing, "name": target.name}
    if isinstance(target, CharucoTarget):
        return {"target_type": "charuco", "squaresX": target.squares_x, "squaresY": target.squares_y,
                "squareSize": target.square_size, "markerSize": target.marker_size, "firstId": target.first_id,
                "name": target.name}
    raise TypeError(f"not a calibration target: {type(target).__name__}")


def board_texture(board, px_per_m: float) -> np.ndarray:
    """Render a target's printed sheet at about ``px_per_m`` (rounded to whole texels per
    tag cell, or per square for ChArUco) as an 8-bit image: white paper, black tags."""
    c = max(1, int(round(px_per_m * board.texture_quantum)))
    return board.texture(c)


# files -------------------------------------------------------------------------------
_LENGTH = {"mm": 1e-3, "m": 1.0}
_ANGLE = {"deg": np.pi / 180.0, "rad": 1.0}


def _pose_to_dict(T: np.ndarray) -> dict:
    xyz, rpy = transform_to_xyz_rpy(T)
    return {"xyz_mm": [float(v) for v in xyz * 1e3], "rpy_deg": [float(v) for v in np.rad2deg(rpy)]}


def _pose_from_dict(d, f: Fields, where: str = "pose") -> np.ndarray:
    d = f.mapping(d, where, ("xyz_mm", "xyz_m", "xyz", "rpy_deg", "rpy_rad", "rpy"))
    xyz = f.quantity(d, "xyz", _LENGTH, [0, 0, 0], n=3, where=where)
    rpy = f.quantity(d, "rpy", _ANGLE, [0, 0, 0], n=3, where=where)
    return xyz_rpy_to_transform(xyz, rpy)


def board_to_dict(board) -> dict:
    if isinstance(board, TagBoard):
        return {"type": "apriltag_grid", "family": FAMILY, "name": board.name,
                "cols": board.cols, "rows": board.rows, "first_id": board.first_id,
                "tag_size_mm": board.tag_size * 1e3, "spacing_mm": board.spacing * 1e3,
                "margin_mm": board.margin * 1e3, "pose": _pose_to_dict(board.T_world_board)}
    if isinstance(board, CharucoTarget):
        return {"type": "charuco", "family": FAMILY, "name": board.name,
                "squares_x": board.squares_x, "squares_y": board.squares_y, "first_id": board.first_id,
                "square_size_mm": board.square_size * 1e3, "marker_size_mm": board.marker_size * 1e3,
                "margin_mm": board.margin * 1e3, "pose": _pose_to_dict(board.T_world_board)}
    if isinstance(board, AprilGrid):
        d = {k: v for k, v in target_to_dict(board).items() if k not in ("target_type", "name")}
        return {"type": "aprilgrid", "family": FAMILY, "name": board.name, **d, "pose": _pose_to_dict(board.T_world_board)}
    raise TypeError(f"not a board: {type(board).__name__}")


def board_from_dict(d: dict, where: str = "board"):
    """A board in the cell from its YAML fields (board_to_dict's): ``type`` apriltag_grid (cols,
    rows, first_id, tag_size_mm, spacing_mm, margin_mm), aprilgrid (Kalibr's fields) or charuco
    (squares_x, squares_y, first_id, square_size_mm, marker_size_mm, margin_mm), with a name and
    a ``pose`` (xyz_mm, rpy_deg). Lengths take _mm or _m, angles _deg or _rad. Errors are one line
    naming where and the board (ValueError)."""
    if not isinstance(d, dict):
        Fields(where, ValueError).fail("document", "expected a mapping of board fields")
    kind = d.get("type", "apriltag_grid")
    name = str(d.get("name", "board"))
    where = f"{where} {name}"
    f = Fields(where, ValueError)
    if d.get("family", FAMILY) != FAMILY:
        f.fail("family", f"{d['family']} is not supported (only {FAMILY})")
    T = _pose_from_dict(d.get("pose"), f)

    def count(key, default, minimum=1):
        return f.number(d.get(key, default), key, integer=True, minimum=minimum)

    def length(key, default):
        return float(f.quantity(d, key, _LENGTH, default))

    if kind == "apriltag_grid":
        return TagBoard(cols=count("cols", 6), rows=count("rows", 4), tag_size=length("tag_size", 0.040),
                        spacing=length("spacing", 0.010), margin=length("margin", 0.010),
                        first_id=count("first_id", 0, 0), T_world_board=T, name=name)
    if kind == "aprilgrid":  # Kalibr's fields plus a name and a pose (a grid in the cell)
        grid = target_from_dict({k: v for k, v in d.items() if k not in ("type", "family", "name", "pose")}
                                | {"target_type": "aprilgrid"}, where)
        grid.name, grid.T_world_board = name, T
        return grid
    if kind == "charuco":
        return CharucoTarget(squares_x=count("squares_x", 9), squares_y=count("squares_y", 7),
                             square_size=length("square_size", 0.030), marker_size=length("marker_size", 0.022),
                             margin=length("margin", 0.030), first_id=count("first_id", 0, 0), T_world_board=T,
                             name=name)
    f.fail("type", f"unknown board type '{kind}' (apriltag_grid, aprilgrid or charuco)")


def boards_to_dict(boards) -> list[dict]:
    return [board_to_dict(b) for b in boards]


def boards_from_dict(items) -> list:
    """Boards from a list of dicts; ids must not repeat across boards (they are data association)."""
    boards = [board_from_dict(d, where=f"boards[{i}]") for i, d in enumerate(items or [])]
    seen: dict[int, str] = {}
    for b in boards:
        ids = b.ids if hasattr(b, "ids") else np.arange(b.first_id, b.first_id + b.n_markers)
        for i in ids:
            if int(i) in seen:
                raise ValueError(f"boards {seen[int(i)]} and {b.name} both use tag id {int(i)}")
            seen[int(i)] = b.name
    return boards


def default_boards(T_world_boards) -> list[TagBoard]:
    """6 x 4 boards of 40 mm tags at the given poses, with disjoint tag ids (24 per board)."""
    return [TagBoard(first_id=24 * k, T_world_board=T, name=f"board{k}") for k, T in enumerate(T_world_boards)]
