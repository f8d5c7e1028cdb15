"""The skin sheet's triangulation: a sheet with three burns, cut into pieces along the burns.

Each burn is its own piece of mesh, joined to the surrounding skin only at the vertices of its
boundary: both pieces own a copy of every boundary vertex, and the physical world ties each pair
together with a MuJoCo ``connect`` constraint that the blade releases as it passes (the approach
MuJoCo's maintainers recommend for cutting a flex). Nothing here touches MuJoCo: the mesh is
plain arrays, drawn from the unit's RNG, so the same seed gives the same mesh everywhere.

Coordinates are metres in the sheet's rest frame (the world's x, y with the sheet lying flat,
centred on the origin). Triangles are counter-clockwise seen from +z.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BurnShape:
    """A burn's outline in the rest frame: a star-shaped polygon around ``centre``.

    Attributes:
        centre: (2,) metres.
        outline: (M, 2) metres, counter-clockwise, the polygon's corners.
        partial: (P, 3) pale partial-thickness spots inside the burn: x, y, radius (m).
    """

    centre: np.ndarray
    outline: np.ndarray
    partial: np.ndarray

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """bool (N,): which points of ``xy`` (N, 2) lie inside the outline (star-shaped test)."""
        d = xy - self.centre
        ang = np.arctan2(d[:, 1], d[:, 0])
        return np.hypot(d[:, 0], d[:, 1]) < self.radius_at(ang)

    def radius_at(self, angle: np.ndarray) -> np.ndarray:
        """The outline's distance from the centre (m) at ``angle`` (rad), linear between corners."""
        d = self.outline - self.centre
        a = np.arctan2(d[:, 1], d[:, 0])
        r = np.hypot(d[:, 0], d[:, 1])
        order = np.argsort(a)
        a, r = a[order], r[order]
        # close the loop across +-pi for the interpolation
        a = np.r_[a[-1] - 2 * np.pi, a, a[0] + 2 * np.pi]
        r = np.r_[r[-1], r, r[0]]
        return np.interp(np.mod(np.asarray(angle) + np.pi, 2 * np.pi) - np.pi, a, r)


@dataclass(frozen=True)
class Piece:
    """One piece of the sheet (the skin, or one burn).

    Attributes:
        rest: (V, 3) float64 vertex positions at rest (m); z = 0 is the sheet's mid-plane.
        triangles: (T, 3) int vertex indices, counter-clockwise from +z.
        uv: (V, 2) texture coordinates in [0, 1] (the whole sheet shares one texture).
        boundary: int (B,) this piece's vertices on a burn boundary, for a burn in order
            around it (the blade's path); for the skin every boundary vertex of every burn.
    """

    rest: np.ndarray
    triangles: np.ndarray
    uv: np.ndarray
    boundary: np.ndarray


@dataclass(frozen=True)
class SheetMesh:
    """The sheet: ``pieces[0]`` is the skin, ``pieces[1 + k]`` burn ``k``.

    ``joints[k]`` is int (B_k, 2): pairs (burn vertex, skin vertex) that coincide at rest and
    are held together until cut, in the order of the burn's boundary.
    """

    size: tuple[float, float]
    burns: tuple[BurnShape, ...]
    pieces: tuple[Piece, ...]
    joints: tuple[np.ndarray, ...]


def sample_burns(rng: np.random.Generator, size: tuple[float, float], count: int,
                 radius: tuple[float, float], corners: int, margin: float) -> tuple[BurnShape, ...]:
    """``count`` non-overlapping random burns on a sheet of ``size`` (m).

    Outline radius = r * (1 + sum of three low harmonics with random phases), so shapes run
    from round to lobed; a burn keeps ``margin`` from the sheet's edge and from other burns.
    """
    half = np.asarray(size, float) / 2
    for _restart in range(50):       # a crowded first draw can leave no room: draw all again
        burns: list[BurnShape] = []
        while len(burns) < count:
            for _attempt in range(100):
                b = _random_burn(rng, half, radius, corners)
                inside = np.all(np.abs(b.outline) <= half - margin)
                if inside and all(np.linalg.norm(b.centre - o.centre) > _max_radius(b) + _max_radius(o) + margin
                                  for o in burns):
                    burns.append(b)
                    break
            else:
                break
        if len(burns) == count:
            return tuple(burns)
    raise ValueError(f"cannot place {count} burns of radius {radius} on a {size} m sheet; "
                     "make the sheet larger or the burns smaller")


def _random_burn(rng: np.random.Generator, half: np.ndarray, radius: tuple[float, float], corners: int) -> BurnShape:
    r = rng.uniform(*radius)
    amps = rng.uniform(0.0, 0.18, 3) * np.array([1.0, 0.7, 0.45])
    phases = rng.uniform(0, 2 * np.pi, 3)
    elong = rng.uniform(1.0, 1.5)      # burns are often longer one way
    tilt = rng.uniform(0, np.pi)
    c = rng.uniform(-half, half)
    ang = np.arange(corners) * 2 * np.pi / corners + rng.uniform(0, 2 * np.pi)
    rr = r * (1 + sum(a * np.cos((k + 2) * ang + p) for k, (a, p) in enumerate(zip(amps, phases))))
    local = np.c_[rr * np.cos(ang) * elong, rr * np.sin(ang)]
    rot = np.array([[np.cos(tilt), -np.sin(tilt)], [np.sin(tilt), np.cos(tilt)]])
    n_partial = int(rng.integers(0, 4))
    partial = np.array([[*c + rng.uniform(-0.5, 0.5, 2) * r, rng.uniform(0.25, 0.5) * r]
                        for _ in range(n_partial)]).reshape(-1, 3)
    return BurnShape(centre=c, outline=c + local @ rot.T, partial=partial)


def _max_radius(b: BurnShape) -> float:
    return float(np.max(np.linalg.norm(b.outline - b.centre, axis=1)))


def build_sheet(size: tuple[float, float], burns: tuple[BurnShape, ...], spacing: float) -> SheetMesh:
    """Triangulate the sheet (Delaunay on a grid plus the burn outlines) and cut it into pieces.

    Grid points closer than half a ``spacing`` to an outline are dropped so the triangulation
    follows the outlines; a triangle belongs to the burn whose outline holds its centroid.
    """
    from scipy.spatial import Delaunay

    half = np.asarray(size, float) / 2
    nx = int(round(size[0] / spacing)) + 1
    ny = int(round(size[1] / spacing)) + 1
    gx, gy = np.meshgrid(np.linspace(-half[0], half[0], nx), np.linspace(-half[1], half[1], ny))
    grid = np.c_[gx.ravel(), gy.ravel()]
    keep = np.ones(len(grid), bool)
    for b in burns:
        d = grid - b.centre
        r_out = b.radius_at(np.arctan2(d[:, 1], d[:, 0]))
        dist = np.hypot(d[:, 0], d[:, 1])
        keep &= np.abs(dist - r_out) > 0.5 * spacing
    points = np.concatenate([grid[keep], *[b.outline for b in burns]])
    tri = Delaunay(points).simplices
    # counter-clockwise from +z
    a, b_, c = (points[tri[:, k]] for k in range(3))
    cross = (b_[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b_[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    tri = np.where((cross < 0)[:, None], tri[:, [0, 2, 1]], tri)
    tri = tri[np.abs(cross) > 1e-12]
    centroid = points[tri].mean(axis=1)
    owner = np.zeros(len(tri), int)                     # 0 skin, 1 + k burn k
    for k, b in enumerate(burns):
        owner[b.contains(centroid)] = 1 + k
    uv = (points - (-half)) / (2 * half)
    pieces: list[Piece] = []
    joints: list[np.ndarray] = []
    skin_tris = tri[owner == 0]
    skin_vertices = np.unique(skin_tris)
    skin_index = -np.ones(len(points), int)
    skin_index[skin_vertices] = np.arange(len(skin_vertices))
    skin_boundary: list[int] = []
    burn_pieces: list[Piece] = []
    for k, b in enumerate(burns):
        mine = tri[owner == 1 + k]
        if len(mine) == 0:
            raise ValueError(f"burn {k} got no triangles: the mesh spacing {spacing} m is too coarse for it")
        verts = np.unique(mine)
        shared = np.intersect1d(verts, skin_vertices)
        # boundary in order around the burn (star-shaped: angle about the centre orders it)
        d = points[shared] - b.centre
        shared = shared[np.argsort(np.arctan2(d[:, 1], d[:, 0]))]
        local = -np.ones(len(points), int)
        local[verts] = np.arange(len(verts))
        burn_pieces.append(Piece(rest=_lift(points[verts]), triangles=local[mine], uv=uv[verts],
                                 boundary=local[shared]))
        joints.append(np.c_[local[shared], skin_index[shared]])
        skin_boundary += skin_index[shared].tolist()
    pieces.append(Piece(rest=_lift(points[skin_vertices]), triangles=skin_index[skin_tris],
                        uv=uv[skin_vertices], boundary=np.asarray(skin_boundary, int)))
    pieces += burn_pieces
    return SheetMesh(size=tuple(size), burns=tuple(burns), pieces=tuple(pieces), joints=tuple(joints))


def _lift(xy: np.ndarray) -> np.ndarray:
    return np.c_[xy, np.zeros(len(xy))]


def edge_vertices(piece: Piece, size: tuple[float, float], tol: float = 1e-9) -> np.ndarray:
    """int: the piece's vertices on the sheet's outer edge (pinned to the bed's frame)."""
    half = np.asarray(size, float) / 2
    xy = piece.rest[:, :2]
    on = (np.abs(np.abs(xy[:, 0]) - half[0]) < tol) | (np.abs(np.abs(xy[:, 1]) - half[1]) < tol)
    return np.flatnonzero(on)


def piece_area_centroid(vertices: np.ndarray, triangles: np.ndarray) -> tuple[float, np.ndarray]:
    """Area (m^2) and area-weighted centroid (3,) of a triangulated surface, ``vertices`` (V, 3)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = float(areas.sum())
    centre = ((a + b + c) / 3 * areas[:, None]).sum(axis=0) / max(total, 1e-18)
    return total, centre
