"""The calibration target: ArUco markers and a ChArUco board printed on a floor mat (pure, cv2).

Everything is laid out on one rectangular mat lying flat on the floor in front of the robot. The
mat is described in the robot's ``base`` frame (on the floor under the pelvis, x forward, y left,
z up, metres) with the robot standing at the base origin, so every printed corner has a KNOWN base
position: that is what :mod:`check` compares deprojected pixels against and what the 6-DoF fit
solves for.

Mat image conventions: continuous "edge" coordinates ``(a, b)`` in mat pixels, ``a`` along the
image columns, ``b`` along the rows, ``(0, 0)`` the top-left corner of the top-left pixel. The
mat's top edge is its FAR edge (largest base x) and its left edge is the robot's left (largest
base y), so the printed markers appear upright in the down-looking camera:
``x = far_x - b * res``, ``y = left_y - a * res`` (``res`` metres per mat pixel).

On the real robot, print the mat (``python -m traj_vln_mj.extrinsics target --out mat.png``) at
``res`` metres per pixel, lay it with its near edge ``near_x`` metres in front of the point under
the pelvis, centred left-right, and measure: the check is only as good as this placement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from traj_vln_mj.errors import ConfigError, UnknownNameError
from traj_vln_mj.toml_config import check_keys, read_toml

#: ArUco dictionaries the target may use (OpenCV names).
DICTIONARIES = ("DICT_4X4_50", "DICT_4X4_100", "DICT_5X5_100", "DICT_6X6_250")


@dataclass(frozen=True, kw_only=True)
class FloorMarker:
    """One ArUco marker on the mat: ``id``, centre ``(x, y)`` in the base frame (metres)."""

    id: int
    x: float
    y: float


@dataclass(frozen=True, kw_only=True)
class BoardSpec:
    """A ChArUco board printed on the mat, upright in the camera image.

    ``squares``: (columns, rows) of chessboard squares; ``square_px`` / ``marker_px``: sizes in mat
    pixels; ``center``: board centre (x, y) in the base frame, metres. Board marker ids are
    ``0 .. n-1`` (floor markers must use other ids).
    """

    squares: tuple[int, int] = (5, 4)
    square_px: int = 60
    marker_px: int = 45
    center: tuple[float, float] = (1.30, 0.0)


@dataclass(frozen=True, kw_only=True)
class MarkerGroup:
    """A rigid piece of the target (e.g. one printed sheet) laid independently of the others:
    its placement relative to them is unknown and is estimated by the joint fit. ``markers``:
    the floor marker ids on it; ``board``: the ChArUco board is on it."""

    name: str
    markers: tuple[int, ...] = ()
    board: bool = False


def _default_markers() -> tuple[FloorMarker, ...]:
    rows = (
        (0.80, (-0.40, 0.0, 0.40)),
        (1.30, (-0.70, 0.70)),
        (1.85, (-0.90, -0.30, 0.30, 0.90)),
        (2.35, (-1.00, -0.35, 0.35, 1.00)),
    )
    out: list[FloorMarker] = []
    for x, ys in rows:
        for y in ys:
            out.append(FloorMarker(id=20 + len(out), x=x, y=y))
    return tuple(out)


@dataclass(frozen=True, kw_only=True)
class CalibrationTarget:
    """Layout of the floor mat (base frame, metres; see the module docstring).

    ``res``: metres per mat pixel. ``near_x`` / ``far_x``: base x of the mat's near / far edge;
    ``half_width``: half the mat's extent in y. ``marker_px``: side of every floor marker in mat
    pixels (a multiple of the marker's bit count + 2). ``thickness``: height of the printed
    surface above the floor (metres).
    """

    dictionary: str = "DICT_4X4_100"
    res: float = 0.002
    near_x: float = 0.45
    far_x: float = 2.75
    half_width: float = 1.40
    marker_px: int = 84
    thickness: float = 0.001
    markers: tuple[FloorMarker, ...] = field(default_factory=_default_markers)
    board: BoardSpec | None = field(default_factory=BoardSpec)
    #: Rigid pieces with unknown relative placement (empty: the whole layout is one rigid mat).
    groups: tuple[MarkerGroup, ...] = ()

    def __post_init__(self) -> None:
        if self.dictionary not in DICTIONARIES:
            raise ConfigError(
                f"target dictionary {self.dictionary!r} is not one of {', '.join(DICTIONARIES)}"
            )
        if not (self.res > 0 and self.far_x > self.near_x and self.half_width > 0):
            raise ConfigError(
                "target needs res > 0, far_x > near_x and half_width > 0 (metres), got "
                f"res={self.res}, near_x={self.near_x}, far_x={self.far_x}, "
                f"half_width={self.half_width}"
            )
        ids = [m.id for m in self.markers]
        if len(set(ids)) != len(ids):
            raise ConfigError(f"target marker ids must be unique, got {ids}")
        low = self.n_board_markers
        bad = [i for i in ids if i < low or i >= self.dictionary_size]
        if bad:
            raise ConfigError(
                f"target floor marker ids {bad} must lie in [{low}, {self.dictionary_size}) "
                f"(ids below {low} belong to the ChArUco board)"
            )
        if self.groups:
            self._check_groups(ids)

    def _check_groups(self, ids: list[int]) -> None:
        names = [g.name for g in self.groups]
        if len(set(names)) != len(names) or not all(n.isidentifier() for n in names):
            raise ConfigError(f"target group names must be unique identifiers, got {names}")
        placed = [i for g in self.groups for i in g.markers]
        if sorted(placed) != sorted(ids):
            raise ConfigError(
                f"every floor marker must be in exactly one target group: markers {sorted(ids)}, "
                f"groups hold {sorted(placed)}"
            )
        boards = sum(g.board for g in self.groups)
        if boards != (self.board is not None):
            raise ConfigError(
                "the ChArUco board must be in exactly one target group"
                if self.board is not None
                else "a target group has board = true but the target has no board"
            )
        empty = [g.name for g in self.groups if not g.markers and not g.board]
        if empty:
            raise ConfigError(f"target groups {empty} hold no marker and no board")

    @property
    def group_names(self) -> tuple[str, ...]:
        """Names of the rigid pieces (``("layout",)`` when the layout is one rigid mat)."""
        return tuple(g.name for g in self.groups) or ("layout",)

    def group_of(self, label: str) -> int:
        """Group index of a correspondence label (``marker20.tl``, ``board.5``; 0 without
        groups)."""
        if not self.groups:
            return 0
        if label.startswith("board."):
            return next(i for i, g in enumerate(self.groups) if g.board)
        mid = int(label.removeprefix("marker").split(".", 1)[0])
        return next(i for i, g in enumerate(self.groups) if mid in g.markers)

    # --- sizes -----------------------------------------------------------------------------------

    @property
    def dictionary_size(self) -> int:
        """Number of markers in the ArUco dictionary."""
        return int(self.dictionary.rsplit("_", 1)[1])

    @property
    def n_board_markers(self) -> int:
        """Number of ArUco markers in the ChArUco board (0 without a board)."""
        if self.board is None:
            return 0
        cols, rows = self.board.squares
        return (cols * rows) // 2

    @property
    def mat_size_px(self) -> tuple[int, int]:
        """Mat image (width, height) in pixels."""
        return (
            int(round(2 * self.half_width / self.res)),
            int(round((self.far_x - self.near_x) / self.res)),
        )

    @property
    def marker_size_m(self) -> float:
        """Side of a floor marker (outer black border), metres."""
        return self.marker_px * self.res

    # --- mat <-> base ----------------------------------------------------------------------------

    def mat_to_base(self, ab: np.ndarray) -> np.ndarray:
        """(N, 2) mat edge coordinates (a, b) -> (N, 3) base-frame points on the mat surface."""
        ab = np.asarray(ab, dtype=np.float64).reshape(-1, 2)
        x = self.far_x - ab[:, 1] * self.res
        y = self.half_width - ab[:, 0] * self.res
        return np.stack([x, y, np.full(len(ab), self.thickness)], axis=1)

    def base_to_mat(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) base (x, y) -> (N, 2) mat edge coordinates (a, b)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return np.stack(
            [(self.half_width - xy[:, 1]) / self.res, (self.far_x - xy[:, 0]) / self.res], axis=1
        )

    def _marker_origin_px(self, marker: FloorMarker) -> tuple[int, int]:
        a, b = self.base_to_mat([[marker.x, marker.y]])[0]
        return int(round(a - self.marker_px / 2)), int(round(b - self.marker_px / 2))

    def _board_origin_px(self) -> tuple[int, int]:
        if self.board is None:
            raise ConfigError("this calibration target has no ChArUco board")
        cols, rows = self.board.squares
        a, b = self.base_to_mat([self.board.center])[0]
        return (
            int(round(a - cols * self.board.square_px / 2)),
            int(round(b - rows * self.board.square_px / 2)),
        )

    # --- known 3D points ------------------------------------------------------------------------

    def marker_corners_base(self) -> dict[int, np.ndarray]:
        """Floor marker id -> (4, 3) base points of its corners in ArUco order (TL, TR, BR, BL)."""
        out = {}
        n = self.marker_px
        for m in self.markers:
            a0, b0 = self._marker_origin_px(m)
            ab = np.array([[a0, b0], [a0 + n, b0], [a0 + n, b0 + n], [a0, b0 + n]], float)
            out[m.id] = self.mat_to_base(ab)
        return out

    def marker_centers_base(self) -> dict[int, np.ndarray]:
        """Floor marker id -> (3,) base point of its centre (as printed, pixel-snapped)."""
        return {k: v.mean(axis=0) for k, v in self.marker_corners_base().items()}

    def board_corners_base(self) -> np.ndarray:
        """(M, 3) base points of the ChArUco chessboard corners, indexed by charuco corner id."""
        if self.board is None:
            return np.zeros((0, 3))
        a0, b0 = self._board_origin_px()
        obj = np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float64)
        # board frame: x along image columns, y along rows, metres of the board's own square size
        scale = self.board.square_px / self._cv_square_len()
        ab = np.stack([a0 + obj[:, 0] * scale, b0 + obj[:, 1] * scale], axis=1)
        return self.mat_to_base(ab)

    # --- OpenCV objects and the printed image -------------------------------------------------

    def cv_dictionary(self) -> cv2.aruco.Dictionary:
        """The OpenCV ArUco dictionary."""
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def _cv_square_len(self) -> float:
        if self.board is None:
            raise ConfigError("this calibration target has no ChArUco board")
        return self.board.square_px * self.res

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV ChArUco board (square / marker lengths in metres)."""
        if self.board is None:
            raise ConfigError("this calibration target has no ChArUco board")
        return cv2.aruco.CharucoBoard(
            tuple(self.board.squares),
            self._cv_square_len(),
            self.board.marker_px * self.res,
            self.cv_dictionary(),
        )

    def mat_image(self) -> np.ndarray:
        """The printable mat: (H, W, 3) uint8, white background, markers and board in black."""
        w, h = self.mat_size_px
        img = np.full((h, w), 255, dtype=np.uint8)
        d = self.cv_dictionary()
        for m in self.markers:
            a0, b0 = self._marker_origin_px(m)
            n = self.marker_px
            if a0 < 0 or b0 < 0 or a0 + n > w or b0 + n > h:
                raise ConfigError(
                    f"floor marker {m.id} at ({m.x}, {m.y}) m does not fit on the mat "
                    f"(x {self.near_x}..{self.far_x}, y +-{self.half_width} m)"
                )
            img[b0 : b0 + n, a0 : a0 + n] = cv2.aruco.generateImageMarker(d, m.id, n)
        if self.board is not None:
            cols, rows = self.board.squares
            bw, bh = cols * self.board.square_px, rows * self.board.square_px
            a0, b0 = self._board_origin_px()
            if a0 < 0 or b0 < 0 or a0 + bw > w or b0 + bh > h:
                raise ConfigError("the ChArUco board does not fit on the mat")
            img[b0 : b0 + bh, a0 : a0 + bw] = self.cv_board().generateImage((bw, bh), marginSize=0)
        return np.repeat(img[:, :, None], 3, axis=2)


def compact_target() -> CalibrationTarget:
    """A 1.2 x 0.9 m mat (25 A4 sheets): 8 markers of 14.4 cm and a 5 x 4 ChArUco board of 10 cm
    squares, near edge 0.55 m ahead; enough for the joint fit from several waist poses."""
    rows = ((0.66, (-0.46, 0.0, 0.46)), (1.0, (-0.46, 0.46)), (1.34, (-0.46, 0.0, 0.46)))
    markers = []
    for x, ys in rows:
        for y in ys:
            markers.append(FloorMarker(id=20 + len(markers), x=x, y=y))
    return CalibrationTarget(
        near_x=0.55,
        far_x=1.45,
        half_width=0.60,
        marker_px=72,
        markers=tuple(markers),
        board=BoardSpec(squares=(5, 4), square_px=50, marker_px=36, center=(1.0, 0.0)),
    )


#: Built-in layouts by name (``extrinsics target --layout``).
LAYOUTS = {"default": CalibrationTarget, "compact": compact_target}


def named_target(name: str) -> CalibrationTarget:
    """A built-in layout (:data:`LAYOUTS`); :class:`UnknownNameError` lists them."""
    if name not in LAYOUTS:
        raise UnknownNameError("target layout", name, LAYOUTS)
    return LAYOUTS[name]()


def target_toml(target: CalibrationTarget, header: str = "") -> str:
    """The layout TOML :func:`load_target` reads back (every field written out)."""
    import tomli_w

    data: dict = {
        "dictionary": target.dictionary,
        "res": target.res,
        "near_x": target.near_x,
        "far_x": target.far_x,
        "half_width": target.half_width,
        "marker_px": target.marker_px,
        "thickness": target.thickness,
        "markers": [{"id": m.id, "x": m.x, "y": m.y} for m in target.markers],
    }
    if target.board is not None:
        b = target.board
        data["board"] = {
            "squares": list(b.squares),
            "square_px": b.square_px,
            "marker_px": b.marker_px,
            "center": list(b.center),
        }
    if target.groups:
        data["groups"] = [
            {"name": g.name, "markers": list(g.markers), "board": g.board} for g in target.groups
        ]
    lines = "".join(f"# {ln}\n" if ln else "#\n" for ln in header.splitlines())
    return lines + tomli_w.dumps(data)


#: The keys of a target layout TOML (see :func:`load_target`).
_TARGET_KEYS = (
    "dictionary",
    "res",
    "near_x",
    "far_x",
    "half_width",
    "marker_px",
    "thickness",
    "markers",
    "board",
    "groups",
)


def load_target(path: str | Path) -> CalibrationTarget:
    """Read a target layout TOML: the :class:`CalibrationTarget` fields, ``[[markers]]`` tables
    (id, x, y), an optional ``[board]`` table (squares, square_px, marker_px, center) and
    optional ``[[groups]]`` tables (name, markers, board: pieces laid independently, their
    relative placement unknown)."""
    path = Path(path)
    raw = read_toml(path, what="calibration target")
    check_keys(raw, _TARGET_KEYS, str(path))
    kwargs = {k: v for k, v in raw.items() if k not in ("markers", "board", "groups")}
    try:
        if "markers" in raw:
            kwargs["markers"] = tuple(FloorMarker(**m) for m in raw["markers"])
        if "board" in raw:
            b = dict(raw["board"])
            for key in ("squares", "center"):
                if key in b:
                    b[key] = tuple(b[key])
            kwargs["board"] = BoardSpec(**b) if b else None
        if "groups" in raw:
            kwargs["groups"] = tuple(
                MarkerGroup(**{**g, "markers": tuple(g.get("markers", ()))}) for g in raw["groups"]
            )
        return CalibrationTarget(**kwargs)
    except TypeError as err:
        raise ConfigError(f"{path}: {err}") from None


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (degrees) between two 3-vectors."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))
