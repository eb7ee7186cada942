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
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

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


@dataclass
class TagBoard:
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
    def n_tags(self) -> int:
        return self.cols * self.rows

    @property
    def cell_size(self) -> float:
        return self.tag_size / _CELLS

    @property
    def pitch(self) -> float:
        return self.tag_size + self.spacing

    @property
    def ids(self) -> np.ndarray:
        return np.arange(self.first_id, self.first_id + self.n_tags)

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

    def corners_world(self) -> np.ndarray:
        """(n_tags, 4, 3) tag corners in the world frame."""
        P = self.corners_board()
        return P @ self.T_world_board[:3, :3].T + self.T_world_board[:3, 3]

    def corners_by_id(self, frame: str = "world") -> dict[int, np.ndarray]:
        P = self.corners_world() if frame == "world" else self.corners_board()
        return {int(i): P[k] for k, i in enumerate(self.ids)}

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


def board_texture(board, px_per_m: float) -> np.ndarray:
    """Render a target's printed sheet at about ``px_per_m`` (rounded to whole texels per
    tag cell, or per square for ChArUco) as an 8-bit image: white paper, black tags."""
    c = max(1, int(round(px_per_m * board.texture_quantum)))
    return board.texture(c)


# files -------------------------------------------------------------------------------
_LENGTH = {"mm": 1e-3, "m": 1.0}
_ANGLE = {"deg": np.pi / 180.0, "rad": 1.0}


def _get_unit(d: dict, base: str, units: dict, default=None, where: str = "board"):
    for unit, scale in units.items():
        key = f"{base}_{unit}"
        if key in d:
            return np.asarray(d[key], dtype=float) * scale
    if base in d:
        raise ValueError(f"{where}: key {base} has no unit (name it {base}_{next(iter(units))})")
    if default is None:
        raise ValueError(f"{where}: key {base}_{next(iter(units))} is missing")
    return np.asarray(default, dtype=float)


def _pose_to_dict(T: np.ndarray) -> dict:
    xyz, rpy = transform_to_xyz_rpy(T)
    return {"xyz_mm": [float(v) for v in xyz * 1e3], "rpy_deg": [float(v) for v in np.rad2deg(rpy)]}


def _pose_from_dict(d: dict, where: str) -> np.ndarray:
    d = d or {}
    xyz = _get_unit(d, "xyz", _LENGTH, [0, 0, 0], where)
    rpy = _get_unit(d, "rpy", _ANGLE, [0, 0, 0], where)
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
    raise TypeError(f"not a board: {type(board).__name__}")


def board_from_dict(d: dict, where: str = "board"):
    kind = d.get("type", "apriltag_grid")
    name = str(d.get("name", "board"))
    where = f"{where} {name}"
    if d.get("family", FAMILY) != FAMILY:
        raise ValueError(f"{where}: family {d['family']} is not supported (only {FAMILY})")
    T = _pose_from_dict(d.get("pose"), where)
    if kind == "apriltag_grid":
        return TagBoard(cols=int(d.get("cols", 6)), rows=int(d.get("rows", 4)),
                        tag_size=float(_get_unit(d, "tag_size", _LENGTH, 0.040, where)),
                        spacing=float(_get_unit(d, "spacing", _LENGTH, 0.010, where)),
                        margin=float(_get_unit(d, "margin", _LENGTH, 0.010, where)),
                        first_id=int(d.get("first_id", 0)), T_world_board=T, name=name)
    if kind == "charuco":
        return CharucoTarget(squares_x=int(d.get("squares_x", 9)), squares_y=int(d.get("squares_y", 7)),
                             square_size=float(_get_unit(d, "square_size", _LENGTH, 0.030, where)),
                             marker_size=float(_get_unit(d, "marker_size", _LENGTH, 0.022, where)),
                             margin=float(_get_unit(d, "margin", _LENGTH, 0.030, where)),
                             first_id=int(d.get("first_id", 0)), T_world_board=T, name=name)
    raise ValueError(f"{where}: unknown board type '{kind}' (apriltag_grid or charuco)")


def boards_to_dict(boards) -> list[dict]:
    return [board_to_dict(b) for b in boards]


def boards_from_dict(items) -> list:
    """Boards from a list of dicts; ids must not repeat across boards (they are data association)."""
    boards = [board_from_dict(d, where=f"boards[{i}]") for i, d in enumerate(items or [])]
    seen: dict[int, str] = {}
    for b in boards:
        ids = b.ids if isinstance(b, TagBoard) else np.arange(b.first_id, b.first_id + b.n_markers)
        for i in ids:
            if int(i) in seen:
                raise ValueError(f"boards {seen[int(i)]} and {b.name} both use tag id {int(i)}")
            seen[int(i)] = b.name
    return boards


def default_boards(T_world_boards) -> list[TagBoard]:
    """6 x 4 boards of 40 mm tags at the given poses, with disjoint tag ids (24 per board)."""
    return [TagBoard(first_id=24 * k, T_world_board=T, name=f"board{k}") for k, T in enumerate(T_world_boards)]
