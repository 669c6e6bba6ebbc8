"""The ground under the signs: a known flat height, or the city mesh's tiles.

Used to bound where a sign can be (a plate hangs between ~0.3 m and ~8 m above the ground) and
to stand the pole on the ground. The mesh is read from ContextCapture-style OBJ tile folders
(``Data/Tile_*/*.obj`` beside a ``metadata.xml`` whose ``SRSOrigin`` the vertices are relative to)
or from a 3D Tiles tileset (its finest level of detail, placed as ``core/tileset.py`` says).

A city production has a thousand OBJ tiles and more, too many to hold at once: its ground
(:class:`TiledGround`) reads a tile only when a point in its extent is asked (the extents come
from ``core/tile_index.py``) and holds a few. A tileset is read whole into one :class:`MeshGround`.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

import numpy as np

from .errors import InputError
from .georef import Georeference
from .obj_mesh import read_obj_triangles
from .tile_index import MIN_FOOTPRINT, footprint_areas

# Outside the mesh's footprint, the ground is a low percentile of the nearest vertices.
GROUND_PERCENTILE = 10.0
GROUND_NEIGHBOURS = 16
# Tiles of an OBJ production held in memory at once (tens of MB each, a few times that read).
MAX_TILES_HELD = 8
# A tile's extent carried into another frame is widened by this much, plus this share of its size.
EXTENT_MARGIN_M = 0.01
EXTENT_MARGIN_SHARE = 1e-3
NO_GROUND = "the city mesh has only vertical faces: no ground under the signs"


def ground_under(surface_z, point_z: float = np.inf) -> float | None:
    """Which of the surfaces a vertical line meets under a point is the ground: the lowest of
    those below the point's height ``point_z`` (heights ``surface_z``, any order); None where
    none is below it. A photogrammetry mesh carries the melted sign, tree crowns and awnings
    above the street, never below it, so the lowest surface is the street."""
    z = np.asarray(surface_z, dtype=np.float64).reshape(-1)
    z = z[z < point_z]
    return float(z.min()) if len(z) else None


class FlatGround:
    """Ground at one height ``z`` (local frame)."""

    def __init__(self, z: float):
        self.z = float(z)

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        return np.full(len(np.asarray(xy).reshape(-1, 2)), self.z)


class ReframedGround:
    """A ground known in another frame (``move`` takes this frame's local coordinates to that
    one's, ``back`` the reverse: ``core.crs.reframe``), asked in this one."""

    def __init__(self, ground, move, back):
        self.ground, self.move, self.back = ground, move, back

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        there = self.move.points(np.column_stack([xy, np.zeros(len(xy))]))
        there[:, 2] = self.ground.height_at(there[:, :2])
        return self.back.points(there)[:, 2]


class MeshGround:
    """Ground heights from city-mesh triangles ``[T, 3, 3]`` (local frame).

    The height at (x, y) is the ground among the surfaces a vertical line there meets
    (:func:`ground_under`). Where the line meets no triangle (outside the tiles), the nearest
    vertices' low percentile stands in. ``walls_only_ok``: accept triangles none of which has a
    footprint (a tile of walls still has vertices to stand in for the ground nearby).
    """

    CELL_M = 4.0

    def __init__(self, triangles: np.ndarray, walls_only_ok: bool = False):
        T = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
        area = footprint_areas(T)
        keep = np.abs(area) > MIN_FOOTPRINT  # vertical walls have no footprint and cannot be the ground
        if not keep.any() and not walls_only_ok:
            raise ValueError("a mesh ground needs triangles with a footprint")
        self.triangles, self._area = T[keep], area[keep]
        self.corners = CornerHeights(T)
        footprints = self.triangles[:, :, :2]
        self._cells = _BoxCells(footprints.min(axis=1), footprints.max(axis=1), self.CELL_M)

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        out = self.lowest_surface(xy)
        for k in np.flatnonzero(np.isnan(out)):
            out[k] = height_near(*self.corners.nearest(xy[k]))
        return out

    def lowest_surface(self, xy: np.ndarray) -> np.ndarray:
        """The ground among the triangles under each point ``xy [N, 2]``; NaN where there are none."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        out = np.full(len(xy), np.nan)
        for k, (p, idx) in enumerate(zip(xy, self._cells.candidates(xy))):
            z, inside = triangle_heights(self.triangles[idx], self._area[idx], p)
            z = ground_under(z[inside])
            if z is not None:
                out[k] = z
        return out

    def extent(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo [2], hi [2])``: the XY bounding box of the triangles."""
        return self.corners.extent()


def triangle_heights(T: np.ndarray, area: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(heights [M], inside [M])``: where the vertical line through ``p [2]`` meets the plane
    of each triangle ``T [M, 3, 3]`` (``area``: :func:`core.tile_index.footprint_areas`), and
    whether it meets the triangle itself (its edges included)."""
    a, b, c = T[:, 0], T[:, 1], T[:, 2]
    # Barycentric weights of p in each triangle's footprint.
    w_b = ((p[0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (p[1] - a[:, 1]) * (c[:, 0] - a[:, 0])) / area
    w_c = ((b[:, 0] - a[:, 0]) * (p[1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (p[0] - a[:, 0])) / area
    w_a = 1.0 - w_b - w_c
    inside = (w_a >= -1e-9) & (w_b >= -1e-9) & (w_c >= -1e-9)
    return w_a * a[:, 2] + w_b * b[:, 2] + w_c * c[:, 2], inside


class CornerHeights:
    """The corners of a mesh's triangles ``[T, 3, 3]`` (each as often as it is a corner), found
    by their XY distance: what stands in for the ground where no surface is under a point."""

    def __init__(self, triangles: np.ndarray):
        from scipy.spatial import cKDTree

        self.vertices = np.asarray(triangles, dtype=np.float64).reshape(-1, 3)
        self._tree = cKDTree(self.vertices[:, :2])

    def nearest(self, p: np.ndarray, k: int = GROUND_NEIGHBOURS) -> tuple[np.ndarray, np.ndarray]:
        """``(distances [k], heights [k])`` of the ``k`` corners nearest to ``p [2]`` in XY (fewer
        where the mesh has fewer)."""
        d, near = self._tree.query(p, k=min(k, len(self.vertices)))
        return np.atleast_1d(d), self.vertices[np.atleast_1d(near), 2]

    def extent(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo [2], hi [2])``: the XY bounding box of the corners."""
        xy = self.vertices[:, :2]
        return xy.min(axis=0), xy.max(axis=0)


def height_near(distances: np.ndarray, heights: np.ndarray, k: int = GROUND_NEIGHBOURS) -> float:
    """The ground where no surface is above or below: a low percentile of the ``k`` nearest
    vertices' heights (of candidates at ``distances``, any order, from any number of meshes)."""
    nearest = np.argsort(np.asarray(distances), kind="stable")[:k]
    return float(np.percentile(np.asarray(heights)[nearest], GROUND_PERCENTILE))


class _BoxCells:
    """Which boxes ``lo, hi [K, 2]`` cover each square cell of a grid (a sorted table of
    (cell, box) pairs), for finding the few boxes, triangles' footprints or tiles' extents, a
    point falls in."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, cell_m: float):
        self.lo, self.hi, self.cell_m = lo, hi, cell_m
        if len(lo) == 0:
            self._origin, self._keys, self._boxes, self._rows = np.zeros(2), np.zeros(0, np.int64), None, 1
            return
        self._origin = lo.min(axis=0)
        first = np.floor((lo - self._origin) / cell_m).astype(np.int64)
        last = np.floor((hi - self._origin) / cell_m).astype(np.int64)
        self._rows = int(last[:, 1].max()) + 1
        wide, tall = last[:, 0] - first[:, 0] + 1, last[:, 1] - first[:, 1] + 1
        count = wide * tall
        owner = np.repeat(np.arange(len(lo)), count)
        k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
        i = first[owner, 0] + k // tall[owner]
        j = first[owner, 1] + k % tall[owner]
        keys = i * self._rows + j
        order = np.argsort(keys, kind="stable")
        self._keys, self._boxes = keys[order], owner[order]

    def candidates(self, xy: np.ndarray) -> list[np.ndarray]:
        """For each point ``xy [N, 2]``, the boxes whose cells it falls in (not all contain it)."""
        if self._boxes is None:
            return [np.zeros(0, np.int64)] * len(xy)
        cell = np.floor((xy - self._origin) / self.cell_m).astype(np.int64)
        ok = (cell >= 0).all(axis=1) & (cell[:, 1] < self._rows)
        keys = np.where(ok, cell[:, 0] * self._rows + cell[:, 1], -1)
        lo = np.searchsorted(self._keys, keys, side="left")
        hi = np.searchsorted(self._keys, keys, side="right")
        return [self._boxes[a:b] if good else self._boxes[:0] for a, b, good in zip(lo, hi, ok)]

    def pairs(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(point index [M], box index [M])`` of every point ``xy [N, 2]`` inside a box."""
        found = self.candidates(xy)
        points = np.repeat(np.arange(len(xy)), [len(f) for f in found]).astype(np.int64)
        boxes = np.concatenate(found).astype(np.int64) if found else np.zeros(0, np.int64)
        inside = ((xy[points] >= self.lo[boxes]) & (xy[points] <= self.hi[boxes])).all(axis=1)
        return points[inside], boxes[inside]


class TiledGround:
    """The ground of an OBJ production, reading only the tiles under the asked points.

    ``extents`` (``core.tile_index``) say where each tile lies in the production's frame;
    ``to_local`` takes the production's coordinates ``[N, 3]`` into this ground's frame. A tile is
    read when a point falls in its extent, into a :class:`MeshGround`; at most ``max_tiles`` are
    held, the least recently asked dropped first. The answers are those of one MeshGround of
    every tile's triangles. Safe to ask from several threads (one answers at a time).
    """

    def __init__(self, extents, to_local, max_tiles: int = MAX_TILES_HELD, read=None):
        import threading

        # ``read(extent)``: a tile's triangles [T, 3, 3] in the production's frame (OBJ by default).
        self._read = read or (lambda extent: read_obj_triangles(extent.path))
        self._tiles = [e for e in extents if e.triangles]
        if not self._tiles:
            raise ValueError("a tiled ground needs tiles with triangles")
        self._to_local = to_local
        self.max_tiles = max(1, int(max_tiles))
        self.tiles_read = 0   # tile files read so far (a tile dropped and asked again counts again)
        self._held: "OrderedDict[int, MeshGround]" = OrderedDict()
        self._lock = threading.Lock()
        self._lo, self._hi = self._local_extents()
        size = float(np.median(np.max(self._hi - self._lo, axis=1)))
        self._grid = _BoxCells(self._lo, self._hi, max(size, 1.0))

    def __getstate__(self):
        # Sent to another process (a cluster's task): the index goes, the tiles read here and the
        # lock stay (the other side reads what it asks for).
        state = dict(self.__dict__)
        del state["_lock"]
        state["_held"] = OrderedDict()
        return state

    def __setstate__(self, state):
        import threading

        self.__dict__.update(state)
        self._lock = threading.Lock()

    @property
    def held_tiles(self) -> list[Path]:
        """The tile files now read and held, least recently asked first."""
        return [self._tiles[k].path for k in self._held]

    def extent(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lo [2], hi [2])``: the XY bounding box of all tiles (from the index: no tile read)."""
        return self._lo.min(axis=0), self._hi.max(axis=0)

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        with self._lock:
            points, tiles = self._grid.pairs(xy)
            out = np.full(len(xy), np.inf)
            # Tiles already held first, so that reading the others drops none still needed.
            wanted = sorted(set(tiles.tolist()), key=lambda k: (k not in self._held, k))
            for k in wanted:
                mine = points[tiles == k]
                # The lowest surface of all tiles is the lowest of each tile's lowest.
                out[mine] = np.fmin(out[mine], self._tile(k).lowest_surface(xy[mine]))
            for i in np.flatnonzero(~np.isfinite(out)):
                out[i] = self._height_near(xy[i])
            return out

    def _height_near(self, p: np.ndarray) -> float:
        """:func:`height_near` over every tile: tiles in order of their distance to ``p`` until
        no further one can hold a nearer vertex than the nearest ``GROUND_NEIGHBOURS`` found."""
        gap = np.linalg.norm(np.maximum(0.0, np.maximum(self._lo - p, p - self._hi)), axis=1)
        distances, heights = [], []
        for k in np.argsort(gap, kind="stable"):
            if len(distances) >= GROUND_NEIGHBOURS and np.sort(distances)[GROUND_NEIGHBOURS - 1] < gap[k]:
                break
            d, z = self._tile(int(k)).corners.nearest(p)
            distances.extend(d.tolist())
            heights.extend(z.tolist())
        return height_near(distances, heights)

    def _tile(self, k: int) -> MeshGround:
        ground = self._held.get(k)
        if ground is not None:
            self._held.move_to_end(k)
            return ground
        T = self._read(self._tiles[k])
        self.tiles_read += 1
        ground = MeshGround(self._to_local(T.reshape(-1, 3)).reshape(-1, 3, 3), walls_only_ok=True)
        self._held[k] = ground
        while len(self._held) > self.max_tiles:
            self._held.popitem(last=False)
        return ground

    def _local_extents(self) -> tuple[np.ndarray, np.ndarray]:
        """Each tile's XY box ``[K, 2]`` in this ground's frame: its box's corners, edge and face
        midpoints carried over, with a margin for a reprojection's bending of the edges."""
        u = np.array([0.0, 0.5, 1.0])
        grid = np.stack(np.meshgrid(u, u, u, indexing="ij"), axis=-1).reshape(-1, 3)      # [27, 3]
        lo = np.array([e.lo for e in self._tiles])
        hi = np.array([e.hi for e in self._tiles])
        points = lo[:, None, :] + grid[None] * (hi - lo)[:, None, :]
        xy = self._to_local(points.reshape(-1, 3))[:, :2].reshape(len(lo), -1, 2)
        lo_xy, hi_xy = xy.min(axis=1), xy.max(axis=1)
        margin = EXTENT_MARGIN_M + EXTENT_MARGIN_SHARE * np.max(hi_xy - lo_xy, axis=1, keepdims=True)
        return lo_xy - margin, hi_xy + margin


def read_mesh_ground(path: str | os.PathLike, georef: Georeference):
    """The ground of the city mesh at ``path`` in ``georef``'s local frame: a :class:`TiledGround`
    reading each tile where asked, its extent from the index for an OBJ production, from the
    contents' glTF bounds for a 3D Tiles tileset (see :func:`_tiled_tileset_ground` for when a
    tileset is one :class:`MeshGround` of the whole mesh, :func:`city_mesh_triangles`, instead).

    Tiles in another CRS than the cameras are reprojected vertex by vertex, as there."""
    from .poses.cc_metadata import read_metadata
    from .tile_index import tile_extents
    from .tileset import city_mesh_source, obj_tiles

    kind, source = city_mesh_source(path)
    if kind == "tileset":
        return _tiled_tileset_ground(source, georef) or read_whole_mesh_ground(path, georef)
    metadata, objs = obj_tiles(source)
    to_local = _into_frame(read_metadata(metadata), georef, (metadata, "SRS"))
    extents = tile_extents(source, objs)
    if not any(e.triangles for e in extents):
        raise InputError(metadata, "SRS", "the city mesh holds no faces")
    if not any(e.footprint for e in extents):
        raise InputError(source, None, NO_GROUND)
    return TiledGround(extents, to_local)


def _tiled_tileset_ground(tileset_path: Path, georef: Georeference):
    """A :class:`TiledGround` of a tileset's finest contents, or None where all of them fit in
    memory at once anyway (``MAX_TILES_HELD``: read whole then, every check made up front), where a
    content's extent cannot be told from its glTF bounds, or where one needs a glTF extension
    (read whole, which reports it as it always did)."""
    from .files import read_bytes
    from .gltf_mesh import extensions_needed, gltf_document, read_gltf_triangles
    from .tile_extent import box_corners, gltf_box
    from .tile_index import TileExtent
    from .tileset import Y_UP_TO_Z_UP, content_kind, placed_tileset, read_b3dm

    tileset, F, tiles_georef = placed_tileset(tileset_path, georef.crs)
    if len(tileset.contents) <= MAX_TILES_HELD:
        return None

    def glb_of(content_path):
        return read_b3dm(content_path).glb if content_kind_of[content_path] == "b3dm" else None

    content_kind_of = {c.path: content_kind(c) for c in tileset.contents}
    placements, extents = {}, []
    for content in tileset.contents:
        glb = glb_of(content.path)
        data = glb if glb is not None else read_bytes(content.path)
        document, _ = gltf_document(content.path, data)
        box = gltf_box(content.path, data)
        if box is None or extensions_needed(document):
            return None
        # composed in float64 first: an Earth-centred placement and F's inverse cancel here
        M = F @ content.placement @ Y_UP_TO_Z_UP
        corners = box_corners(*box) @ M[:3, :3].T + M[:3, 3]
        placements[content.path] = M
        extents.append(TileExtent(content.path, corners.min(axis=0), corners.max(axis=0), 1, True))

    def read(extent):
        M = placements[extent.path]
        V = read_gltf_triangles(extent.path, glb_of(extent.path)).reshape(-1, 3)
        return (V @ M[:3, :3].T + M[:3, 3]).reshape(-1, 3, 3)

    return TiledGround(extents, _into_frame(tiles_georef, georef, (tileset.path, "root")), read=read)


def read_whole_mesh_ground(path: str | os.PathLike, georef: Georeference) -> MeshGround:
    """The ground of every triangle of the city mesh at ``path`` at once, in one MeshGround
    (:func:`city_mesh_triangles`): all of it in memory."""
    from .tileset import city_mesh_source

    T = city_mesh_triangles(path, georef)
    try:
        return MeshGround(T)
    except ValueError:
        raise InputError(city_mesh_source(path)[1], None, NO_GROUND) from None


def city_mesh_triangles(path: str | os.PathLike, georef: Georeference) -> np.ndarray:
    """The triangles ``[T, 3, 3]`` of the city mesh at ``path`` (an OBJ production or a 3D Tiles
    tileset, as :func:`core.tileset.city_mesh_source` tells them apart) in ``georef``'s local frame.

    Tiles in another CRS than the cameras are reprojected vertex by vertex (``core.crs``); where
    either has none (a COLMAP model, say) the user's word that they share a frame is taken. A tileset whose meshes are
    compressed raises :class:`core.gltf_mesh.UnsupportedGltf`.
    """
    from .tileset import city_mesh_source

    kind, source = city_mesh_source(path)
    if kind == "tileset":
        element, tiles_georef, T = _tileset_triangles(source, georef)
    else:
        element, tiles_georef, T = _obj_triangles(source)
    if len(T) == 0:
        raise InputError(element[0], element[1], "the city mesh holds no faces")
    return _into_frame(tiles_georef, georef, element)(T.reshape(-1, 3)).reshape(-1, 3, 3)


def _into_frame(tiles_georef: Georeference, georef: Georeference, element):
    """The function taking the tiles' local coordinates ``[N, 3]`` to ``georef``'s: through
    ``core.crs.reframe``, or where either frame has no CRS (a COLMAP model, say) by the origins
    alone, the user's word that they share a frame taken. ``element`` names the tiles' CRS."""
    if georef.crs is None or tiles_georef.crs is None:
        return lambda X: georef.to_local(tiles_georef.to_crs(X))
    from .crs import reframe

    return reframe(tiles_georef, georef, *element).points


def _obj_triangles(folder: Path):
    """``((metadata.xml, "SRS"), its georeference, triangles [T, 3, 3] relative to SRSOrigin)``."""
    from .poses.cc_metadata import read_metadata
    from .tileset import obj_tiles

    metadata, objs = obj_tiles(folder)
    return (metadata, "SRS"), read_metadata(metadata), np.concatenate([read_obj_triangles(p) for p in objs])


def _tileset_triangles(tileset_path: Path, georef: Georeference):
    """``((tileset.json, "root"), the tiles' georeference, triangles [T, 3, 3] in its local frame)``:
    each content's glTF triangles through y-up to z-up, its placement and the tileset frame."""
    from .gltf_mesh import read_gltf_triangles
    from .tileset import Y_UP_TO_Z_UP, content_kind, placed_tileset, read_b3dm

    tileset, F, tiles_georef = placed_tileset(tileset_path, georef.crs)
    parts = []
    for content in tileset.contents:
        glb = read_b3dm(content.path).glb if content_kind(content) == "b3dm" else None
        V = read_gltf_triangles(content.path, glb).reshape(-1, 3)
        # composed in float64 first: an Earth-centred placement and F's inverse cancel here
        M = F @ content.placement @ Y_UP_TO_Z_UP
        parts.append((V @ M[:3, :3].T + M[:3, 3]).reshape(-1, 3, 3))
    return (tileset.path, "root"), tiles_georef, np.concatenate(parts)
