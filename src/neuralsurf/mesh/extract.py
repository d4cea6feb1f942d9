"""Block-wise marching cubes of a signed distance function, with exact seam welding.

The grid has ``resolution`` samples per axis over ``bounds`` (``resolution - 1`` cells). It is
cut into blocks of ``block`` cells; neighbouring blocks share their boundary plane of samples,
and every sample's coordinate is computed from its *global* integer index, so a shared face is
evaluated at bit-identical points in both blocks. Each marching-cubes vertex lies on a grid
edge; it is keyed by that edge's global identity (lower sample, axis), or by a grid sample when
it falls on one, and its position is recomputed from the global index and the two sample
values. Vertices with equal keys are merged, so the mesh has no duplicate vertices and no
cracks at block seams, and the result does not depend on ``block``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import mcubes
import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from tqdm import tqdm

from neuralsurf.chunks import Chunks
from neuralsurf.distributed import Group
from neuralsurf.errors import NeuralsurfError

SdfFn = Callable[[torch.Tensor], torch.Tensor]
Bounds = tuple[tuple[float, float, float], tuple[float, float, float]]

CHUNK = 1 << 18
# A vertex whose interpolation parameter is this close to an edge end is snapped onto that
# grid sample, so that every edge meeting there produces the same key. Far above the rounding
# of ``index + t`` for any practical resolution, so keys never depend on the block layout.
SNAP = 1e-9


@dataclass
class Mesh:
    """A triangle mesh. vertices: (V, 3) float64; faces: (F, 3) int64, counter-clockwise seen
    from outside; colors: (V, 3) uint8 or None."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
        if self.colors is not None:
            self.colors = np.asarray(self.colors, dtype=np.uint8).reshape(-1, 3)


def _grid(bounds: Bounds, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(bounds[0], dtype=np.float64)
    hi = np.asarray(bounds[1], dtype=np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
        raise NeuralsurfError(
            f"mesh bounds must be (min xyz, max xyz) with max > min, got {bounds}"
        )
    if resolution < 2:
        raise NeuralsurfError(f"mesh resolution must be at least 2, got {resolution}")
    return lo, (hi - lo) / (resolution - 1)


def _evaluate(fn: SdfFn, points: np.ndarray, device: torch.device, chunks: Chunks) -> np.ndarray:
    """fn at points (P, 3) float32, in chunks of at most ``chunks.size``; returns (P,) float64."""

    def chunk(start: int, stop: int) -> np.ndarray:
        x = torch.from_numpy(points[start:stop]).to(device)
        v = fn(x).reshape(-1)
        if v.numel() != len(x):
            raise ValueError(f"sdf_fn returned {v.numel()} values for {len(x)} points")
        return v.detach().double().cpu().numpy()

    with torch.no_grad():
        parts = chunks.map(chunk, len(points))
    return np.concatenate(parts) if parts else np.zeros(0)


def _block_mesh(
    vals: np.ndarray, start: np.ndarray, resolution: int, level: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Marching cubes of one block's values (m0, m1, m2) whose sample (0, 0, 0) is the global
    sample ``start``. Returns vertex keys (V,), positions in global index units (V, 3) and
    faces (F, 3) into them."""
    v, f = mcubes.marching_cubes(vals, level)
    if len(f) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    lower = np.floor(v).astype(np.int64)
    frac = v - lower
    axis = frac.argmax(1)
    on_edge = frac.max(1) > 0
    upper = lower.copy()
    upper[np.arange(len(v)), axis] += on_edge
    f0 = vals[lower[:, 0], lower[:, 1], lower[:, 2]]
    f1 = vals[upper[:, 0], upper[:, 1], upper[:, 2]]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(on_edge, (level - f0) / (f1 - f0), 0.0)
    t = np.nan_to_num(t, nan=0.0)
    at_upper = on_edge & (t >= 1 - SNAP)
    at_sample = ~on_edge | (t <= SNAP) | at_upper
    sample = np.where(at_upper[:, None], upper, lower) + start
    code = np.where(at_sample, 3, axis)
    t = np.where(at_sample, 0.0, t)
    sid = (sample[:, 0] * resolution + sample[:, 1]) * resolution + sample[:, 2]
    keys = sid * 4 + code
    pos = sample.astype(np.float64)
    pos[np.arange(len(v)), axis] += t
    # PyMCubes winds faces clockwise seen from the side of larger values (outside for an SDF).
    return keys, pos, f[:, [0, 2, 1]].astype(np.int64)


def _weld(blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> Mesh:
    """One mesh of the blocks' (keys, positions, faces) (:func:`_block_mesh`)."""
    if not blocks:
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    keys, pos, faces = zip(*blocks, strict=True)
    offsets = np.cumsum([0] + [len(k) for k in keys[:-1]])
    all_keys = np.concatenate(keys)
    all_pos = np.concatenate(pos)
    all_faces = np.concatenate([f + o for f, o in zip(faces, offsets, strict=True)])
    _, first, inverse = np.unique(all_keys, return_index=True, return_inverse=True)
    return _clean(all_pos[first], inverse.reshape(-1)[all_faces])


def _clean(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None) -> Mesh:
    """Drop faces with a repeated vertex or zero area, then vertices no face uses."""
    repeated = (faces == np.roll(faces, 1, axis=1)).any(1)
    tri = vertices[faces]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return _compact(vertices, faces[~repeated & (area2 > 0)], colors)


def _compact(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None) -> Mesh:
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return Mesh(vertices[used], remap[faces], None if colors is None else colors[used])


SKIP = np.zeros(0)  # _narrow_band's answer for a block the surface cannot cross
PROBE_STRIDE = 4
"""Samples between the narrow band's probes. A trained SDF flattens away from the surface (on
Spot |sdf| < 0.4 everywhere): on a 512^3 grid, 92% of the samples are within the reach of a
probe every 16 samples (L = 2), so almost nothing could be skipped; 6.9% within that of a
probe every 4 samples, whose probes cost 1.7% of a block's evaluations."""


def _owners(sub: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """For the samples 0..n-1 of one axis cut into sub-cells [sub[k], sub[k+1]]: the sub-cell
    each sample lies in, and the other one it also bounds (the same one unless the sample is
    a probe between two sub-cells)."""
    i = np.arange(n)
    cells = len(sub) - 1
    own = np.clip(np.searchsorted(sub, i, side="right") - 1, 0, cells - 1)
    shared = (i == sub[own]) & (own > 0)
    return own, np.where(shared, own - 1, own)


def _narrow_band(
    sdf_fn: SdfFn,
    coords: list[np.ndarray],
    lipschitz: float,
    step: np.ndarray,
    level: float,
    device: torch.device,
    chunks: Chunks,
) -> np.ndarray | None:
    """One block's sample values, evaluating only the cells the surface can cross.

    The block is probed every :data:`PROBE_STRIDE` samples; the probes cut it into sub-cells.
    A probe farther than ``reach`` (L times a sub-cell's diagonal) from ``level`` proves that
    every sub-cell it is a corner of lies on its side of the surface (the SDF changes by at
    most L per unit length). Those sub-cells' samples get a value on that side (their real
    values are on that side too, so marching cubes makes no face there, and no vertex position
    uses them); the samples of the other sub-cells are evaluated. Returns ``SKIP`` when no
    sub-cell needs evaluating, None when a probe is not finite (the caller evaluates the whole
    block and reports it).
    """
    stride = PROBE_STRIDE
    sub = [np.unique(np.r_[np.arange(0, len(c), stride), len(c) - 1]) for c in coords]
    grids = np.meshgrid(*(c[i] for c, i in zip(coords, sub, strict=True)), indexing="ij")
    probe = _evaluate(sdf_fn, np.stack(grids, -1).reshape(-1, 3), device, chunks)
    probe = probe.reshape(tuple(len(i) for i in sub)) - level
    if not np.all(np.isfinite(probe)):
        return None
    reach = lipschitz * stride * float(step.max()) * 3**0.5
    side = np.where(probe > reach, 1, np.where(probe < -reach, -1, 0)).astype(np.int8)
    n0, n1, n2 = (s - 1 for s in side.shape)
    # A sub-cell's side: that of any of its 8 corners that is far (they cannot disagree).
    cell_side = np.zeros((n0, n1, n2), np.int8)
    for a, b, c in np.ndindex(2, 2, 2):
        cell_side = np.where(cell_side == 0, side[a : a + n0, b : b + n1, c : c + n2], cell_side)
    cell_need = cell_side == 0
    if not cell_need.any():
        return SKIP
    owners = [_owners(sub[a], len(coords[a])) for a in range(3)]
    need = np.zeros(tuple(len(c) for c in coords), bool)
    for a, b, c in np.ndindex(2, 2, 2):
        need |= cell_need[np.ix_(owners[0][a], owners[1][b], owners[2][c])]
    own = cell_side[np.ix_(owners[0][0], owners[1][0], owners[2][0])]
    vals = level + own * reach  # evaluated samples are overwritten below
    idx = np.nonzero(need)
    points = np.stack([coords[a][idx[a]] for a in range(3)], -1)
    vals[idx] = _evaluate(sdf_fn, points, device, chunks)
    return vals


def extract_mesh(
    sdf_fn: SdfFn,
    bounds: Bounds,
    resolution: int,
    block: int = 128,
    level: float = 0.0,
    progress: bool = True,
    device: torch.device | str = "cpu",
    lipschitz: float | None = 2.0,
    group: Group | None = None,
) -> Mesh | None:
    """Triangle mesh of ``{x : sdf_fn(x) = level}`` inside ``bounds``.

    sdf_fn: (P, 3) float32 tensor on ``device`` -> (P,) tensor, negative inside; it is called
    under ``torch.no_grad()`` with at most ``min(2**18, (block + 1)**3)`` points at a time
    (fewer after a GPU out-of-memory error: the chunk halves and is retried, see
    :class:`~neuralsurf.chunks.Chunks`).
    bounds: ((xmin, ymin, zmin), (xmax, ymax, zmax)); resolution: samples per axis of the whole
    grid; block: cells per axis of one marching-cubes block. (Vertex colours, from a colour
    network: :func:`neuralsurf.mesh.texture.vertex_colors`.)

    Memory: O((block + 1)**3) floats for one block's samples and values, plus the output mesh
    (O(surface cells), kept as vertex keys and positions until welding); never
    O(resolution**3). Blocks whose samples are all on one side of ``level`` are skipped.
    With ``lipschitz`` L, a block is first probed on a grid 4x coarser, and only the sub-cells
    of that grid the surface can cross are evaluated in full (a narrow band around the
    surface, see :func:`_narrow_band`; an SDF changes by at most L per unit length); a block
    with none is skipped. L = 2 leaves room for a trained SDF's gradient norm exceeding 1;
    None evaluates every sample.

    With a process ``group`` of several processes (torchrun), each marches every
    ``world``-th block and rank 0 welds all of them: rank 0 returns the mesh, the others None.

    The mesh is oriented outward (towards larger values), has no duplicate vertices and no
    degenerate faces, and is identical for every ``block``. Seams are exact when ``sdf_fn`` is
    deterministic per point; a network whose output depends on the batch in its last bits can
    differ across a seam only where a seam sample is within rounding of ``level``.
    """
    lo, step = _grid(bounds, resolution)
    if block < 1:
        raise NeuralsurfError(f"mesh block size must be at least 1 cell, got {block}")
    device = torch.device(device)
    chunks = Chunks(CHUNK, "points")
    cells = resolution - 1
    starts = range(0, cells, block)
    corners = [(x, y, z) for x in starts for y in starts for z in starts]
    group = group or Group()
    corners = corners[group.rank :: group.world]
    blocks = []  # (keys, positions, faces) of each block the surface crosses
    for corner in tqdm(corners, desc="marching cubes", unit="block", disable=not progress):
        axes = [np.arange(s, min(s + block, cells) + 1) for s in corner]
        shape = tuple(len(a) for a in axes)
        coords = [(lo[i] + a * step[i]).astype(np.float32) for i, a in enumerate(axes)]
        vals = None
        if lipschitz is not None and block >= 16:
            vals = _narrow_band(sdf_fn, coords, lipschitz, step, level, device, chunks)
            if vals is SKIP:
                continue
        if vals is None:
            points = np.stack(np.meshgrid(*coords, indexing="ij"), -1).reshape(-1, 3)
            vals = _evaluate(sdf_fn, points, device, chunks).reshape(shape)
            del points
        if not np.all(np.isfinite(vals)):
            raise NeuralsurfError(
                f"the SDF returned NaN or inf at {np.count_nonzero(~np.isfinite(vals))} grid "
                f"samples of the block at grid index {corner}"
            )
        if vals.min() > level or vals.max() < level:
            continue
        k, p, f = _block_mesh(vals, np.array(corner, dtype=np.int64), resolution, level)
        if len(f):
            blocks.append((k, p, f))
    if group.active:
        parts = group.gather(blocks)
        if parts is None:
            return None
        blocks = [b for part in parts for b in part]
    mesh = _weld(blocks)
    mesh.vertices = lo + mesh.vertices * step
    return mesh


def crop_to_sphere(mesh: Mesh, radius: float = 1.0) -> Mesh:
    """The faces whose centroid lies within ``radius`` of the origin.

    A run models the scene inside the unit sphere only: no ray sample ever reaches the
    corners of the cube around it, so the SDF there is unconstrained (hash collisions move it
    freely) and its zero set there is spurious.
    """
    if len(mesh.faces) == 0:
        return mesh
    centroid = mesh.vertices[mesh.faces].mean(1)
    inside = np.einsum("ij,ij->i", centroid, centroid) <= radius * radius
    return _compact(mesh.vertices, mesh.faces[inside], mesh.colors)


def keep_largest_component(mesh: Mesh) -> Mesh:
    """The connected component (faces linked through shared vertices) with the most faces."""
    if len(mesh.faces) == 0:
        return mesh
    f = mesh.faces
    n = len(mesh.vertices)
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    graph = coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    face_label = labels[f[:, 0]]
    largest = np.bincount(face_label).argmax()
    return _compact(mesh.vertices, f[face_label == largest], mesh.colors)


def transform(mesh: Mesh, matrix: np.ndarray) -> Mesh:
    """The mesh mapped by a 4x4 affine matrix; faces are flipped when it mirrors, so the mesh
    stays outward-oriented."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"expected a 4x4 matrix, got shape {m.shape}")
    vertices = mesh.vertices @ m[:3, :3].T + m[:3, 3]
    faces = mesh.faces[:, [0, 2, 1]] if np.linalg.det(m[:3, :3]) < 0 else mesh.faces.copy()
    colors = None if mesh.colors is None else mesh.colors.copy()
    return Mesh(vertices, faces, colors)
