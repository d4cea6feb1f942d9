"""Surface metrics: exact point-to-mesh distance, Chamfer distance and F-score, view culling."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from neuralsurf.data.cameras import project
from neuralsurf.errors import NeuralsurfError
from neuralsurf.mesh.extract import Mesh
from neuralsurf.mesh.io import PointCloud

# Point-triangle pairs evaluated at once: keeps the ~40 temporaries of the distance kernel in
# cache (measured fastest); candidates are gathered in batches of BALL pairs. FIRST_K nearest
# patches of PATCH triangles give each point its first upper bound; patches are searched in
# groups whose sizes differ by at most GROUP_RATIO.
PAIRS = 1 << 16
BALL = 1 << 22
FIRST_K = 2
PATCH = 16
GROUP_RATIO = 2.0


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]


def _closest_soa(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points (3, M) on triangles (a, b, c) to points p, all (3, M) float64."""
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4

    def ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
        return num / np.where(den != 0, den, 1.0)

    denom = va + vb + vc
    v, w = ratio(vb, denom), ratio(vc, denom)
    face = np.ones(len(v), dtype=bool)
    e_bc = ratio(d4 - d3, (d4 - d3) + (d5 - d6))
    # Regions in reverse order of Ericson's tests, so that the earlier tests win.
    regions = (
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), 1.0 - e_bc, e_bc),  # edge BC
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), 0.0, ratio(d2, d2 - d6)),  # edge AC
        ((d6 >= 0) & (d5 <= d6), 0.0, 1.0),  # vertex C
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), ratio(d1, d1 - d3), 0.0),  # edge AB
        ((d3 >= 0) & (d4 <= d3), 1.0, 0.0),  # vertex B
        ((d1 <= 0) & (d2 <= 0), 0.0, 0.0),  # vertex A
    )
    for inside, rv, rw in regions:
        v = np.where(inside, rv, v)
        w = np.where(inside, rw, w)
        face &= ~inside
    q = a + v * ab + w * ac
    # Ericson's tests assume a proper triangle (with a == b every point passes the edge-AB
    # test); triangles of (numerically) zero area are measured as their edges instead.
    aa, cc, ac_ab = _dot(ab, ab), _dot(ac, ac), _dot(ab, ac)
    bad = ~(aa * cc - ac_ab * ac_ab > 1e-20 * aa * cc) | (face & ~(denom > 0))
    if np.any(bad):
        q[:, bad] = _closest_on_edges(p[:, bad], a[:, bad], b[:, bad], c[:, bad])
    return q


def _closest_on_edges(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points (3, M) on the three edges of (degenerate) triangles."""
    best = np.full(p.shape[1], np.inf)
    q = np.empty_like(p)
    for s, e in ((a, b), (b, c), (c, a)):
        se = e - s
        den = _dot(se, se)
        t = np.clip(_dot(p - s, se) / np.where(den > 0, den, 1.0), 0.0, 1.0)
        x = s + t * se
        d = _dot(p - x, p - x)
        better = d < best
        best[better] = d[better]
        q[:, better] = x[:, better]
    return q


def closest_point_on_triangle(
    p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> np.ndarray:
    """Closest points (M, 3) on triangles (a, b, c) to points p, all (M, 3) float64.

    Ericson, Real-Time Collision Detection, 5.1.5: classify p against the Voronoi regions of
    the vertices, then the edges, then the face. Degenerate triangles (zero area up to
    rounding) are measured as their three edges.
    """
    soa = [np.ascontiguousarray(np.asarray(x, dtype=np.float64).T) for x in (p, a, b, c)]
    with np.errstate(divide="ignore", invalid="ignore"):
        return _closest_soa(*soa).T


def triangle_distance(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Distances (M,) from points p (M, 3) to triangles tri (M, 3, 3)."""
    q = closest_point_on_triangle(p, tri[:, 0], tri[:, 1], tri[:, 2])
    return np.linalg.norm(np.asarray(p) - q, axis=1)


@dataclass
class _Triangles:
    """Triangles in structure-of-arrays form, (3, T) or (T,), for the distance kernels."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    centroid: np.ndarray
    radius: np.ndarray
    """Distance from the centroid to the farthest corner."""
    normal: np.ndarray
    """Unit normal, zero for a degenerate triangle."""
    offset: np.ndarray
    """normal . a"""

    @classmethod
    def of(cls, tri: np.ndarray) -> _Triangles:
        centroid = tri.mean(1)
        radius = np.linalg.norm(tri - centroid[:, None], axis=2).max(1)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.where(length > 0, n / np.where(length > 0, length, 1.0), 0.0)
        soa = [np.ascontiguousarray(x.T) for x in (tri[:, 0], tri[:, 1], tri[:, 2], centroid, n)]
        return cls(soa[0], soa[1], soa[2], soa[3], radius, soa[4], (n * tri[:, 0]).sum(1))


def _pair_distance(points: np.ndarray, tris: _Triangles, pi: np.ndarray, ti: np.ndarray):
    """Exact distances (M,) between points[:, pi] (points: (3, P)) and triangles ti."""
    out = np.empty(len(pi))
    with np.errstate(divide="ignore", invalid="ignore"):
        for s in range(0, len(pi), PAIRS):
            i, t = pi[s : s + PAIRS], ti[s : s + PAIRS]
            p = points[:, i]
            q = _closest_soa(p, tris.a[:, t], tris.b[:, t], tris.c[:, t])
            out[s : s + len(i)] = np.sqrt(_dot(p - q, p - q))
    return out


def _lower_bound(points: np.ndarray, tris: _Triangles, pi: np.ndarray, ti: np.ndarray):
    """Cheap lower bounds (M,) on the pair distances: the larger of the distance to the
    triangle's plane and the distance to its bounding sphere (centroid, radius)."""
    p = points[:, pi]
    plane = np.abs(_dot(tris.normal[:, ti], p) - tris.offset[ti])
    e = p - tris.centroid[:, ti]
    return np.maximum(plane, np.sqrt(_dot(e, e)) - tris.radius[ti])


def _morton(x: np.ndarray) -> np.ndarray:
    """Morton (Z-order) codes (N,) uint64 of points (N, 3), 21 bits per axis."""
    lo, hi = x.min(0), x.max(0)
    q = ((x - lo) / np.maximum(hi - lo, 1e-300) * (2**21 - 1)).astype(np.uint64)
    code = np.zeros(len(x), dtype=np.uint64)
    for axis in range(3):
        v = q[:, axis]
        for shift, mask in (
            (32, 0x1F00000000FFFF),
            (16, 0x1F0000FF0000FF),
            (8, 0x100F00F00F00F00F),
            (4, 0x10C30C30C30C30C3),
            (2, 0x1249249249249249),
        ):
            v = (v | (v << np.uint64(shift))) & np.uint64(mask)
        code |= v << np.uint64(axis)
    return code


def _nearest_patches(
    points: np.ndarray,
    tris: _Triangles,
    members: np.ndarray,
    centre: np.ndarray,
    best: np.ndarray,
    tree: cKDTree | None = None,
) -> np.ndarray:
    """best (P,) lowered to the distance to the triangles of each point's FIRST_K nearest
    patches (by centre); points: (3, P)."""
    tree = cKDTree(centre) if tree is None else tree
    k = min(FIRST_K, len(centre))
    ip = tree.query(points.T, k=k, workers=-1)[1].reshape(-1, k)
    pi = np.repeat(np.arange(points.shape[1]), k * PATCH)
    d = _pair_distance(points, tris, pi, members[ip].reshape(-1)).reshape(-1, k * PATCH)
    return np.minimum(best, d.min(1))


def _search_group(
    points: np.ndarray,
    best: np.ndarray,
    tris: _Triangles,
    members: np.ndarray,
    centre: np.ndarray,
    pad: np.ndarray,
    upper_bound: float,
    slack: float,
) -> None:
    """Lower ``best`` (P,) to the exact distance to the triangles of a group of patches.

    points: (3, P); members: (N, PATCH) triangle indices of each patch; centre: (N, 3); pad:
    (N,), every triangle of a patch lies within its pad of the centre, so a patch can hold a
    triangle nearer than ``best`` only if its centre is within best + pad. Where ``best`` is
    large for this group, the triangles of the nearest patches first lower it (so the search
    radius depends on this group only); a ball query then gives every candidate patch, whose
    triangles are measured exactly unless a cheap lower bound (plane, bounding sphere) already
    rules them out.
    """
    tree = cKDTree(centre)
    pts = points.T
    far = np.flatnonzero(best > 2 * pad.max())
    if far.size:
        best[far] = _nearest_patches(points[:, far], tris, members, centre, best[far], tree)
    reach = np.minimum(best, upper_bound) + pad.max() + slack
    counts = tree.query_ball_point(pts, reach, return_length=True, workers=-1)
    todo = np.flatnonzero(counts)
    counts = counts[todo]
    ends = np.cumsum(counts)
    start = 0
    while start < todo.size:
        base = ends[start - 1] if start else 0
        stop = max(start + 1, int(np.searchsorted(ends, base + BALL // PATCH, side="right")))
        ids = todo[start:stop]
        lists = tree.query_ball_point(pts[ids], reach[ids], return_sorted=False, workers=-1)
        patch = np.fromiter(
            itertools.chain.from_iterable(lists), dtype=np.int64, count=int(ends[stop - 1] - base)
        )
        owner = np.repeat(ids, counts[start:stop])
        e = pts[owner] - centre[patch]
        keep = np.sqrt((e * e).sum(1)) <= np.minimum(best[owner], upper_bound) + pad[patch] + slack
        patch, owner = patch[keep], owner[keep]
        for s in range(0, len(patch), PAIRS // PATCH):
            i = np.repeat(owner[s : s + PAIRS // PATCH], PATCH)
            t = members[patch[s : s + PAIRS // PATCH]].reshape(-1)
            near = _lower_bound(points, tris, i, t) <= np.minimum(best[i], upper_bound) + slack
            i, t = i[near], t[near]
            if len(i):
                d = _pair_distance(points, tris, i, t)
                first = np.flatnonzero(np.r_[True, i[1:] != i[:-1]])
                np.minimum.at(best, i[first], np.minimum.reduceat(d, first))
        start = stop


def point_to_mesh_distance(
    points: np.ndarray, mesh: Mesh, upper_bound: float | None = None
) -> np.ndarray:
    """Exact Euclidean distance (P,) from points (P, 3) to the triangles of ``mesh``.

    Triangles are sorted along a Morton curve and cut into patches of PATCH consecutive
    triangles; a k-d tree over patch centres finds, for each point, every patch that could
    hold a nearer triangle than the best found so far (see ``_search_group``), and those
    triangles are measured exactly (Ericson's closest point) unless their plane or bounding
    sphere is already farther. Patches are grouped by size (within GROUP_RATIO) so a few large
    ones do not widen every search. Cost grows with the area of surface within about a patch
    size of the nearest distance: near-surface points are cheap, points far from a finely
    tessellated surface cost more. With ``upper_bound``, distances up to it are exact and
    larger ones are only guaranteed to exceed it (much cheaper for far points).
    """
    points = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3).T)
    if len(mesh.faces) == 0:
        raise NeuralsurfError("cannot measure distances to a mesh with no faces")
    tri = mesh.vertices[mesh.faces]
    tri = tri[np.argsort(_morton(tri.mean(1)), kind="stable")]
    tris = _Triangles.of(tri)
    n = len(tri)
    members = np.minimum(np.arange(-(-n // PATCH) * PATCH), n - 1).reshape(-1, PATCH)
    cen = tris.centroid.T[members]
    centre = 0.5 * (cen.min(1) + cen.max(1))
    pad = (np.linalg.norm(cen - centre[:, None], axis=2) + tris.radius[members]).max(1)
    slack = 1e-9 * (float(np.abs(tri).max()) + float(np.abs(points).max(initial=0.0)))
    group = np.floor(np.log(np.maximum(pad, pad.max() * 1e-6 + 1e-300)) / np.log(GROUP_RATIO))
    labels, sizes = np.unique(group, return_counts=True)
    best = _nearest_patches(points, tris, members, centre, np.full(points.shape[1], np.inf))
    ub = math.inf if upper_bound is None else float(upper_bound)
    for g in labels[np.argsort(-sizes, kind="stable")]:
        sel = group == g
        _search_group(points, best, tris, members[sel], centre[sel], pad[sel], ub, slack)
    return best


def _triangle_areas(mesh: Mesh) -> np.ndarray:
    tri = mesh.vertices[mesh.faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def surface_area(mesh: Mesh) -> float:
    return float(_triangle_areas(mesh).sum())


def sample_surface(mesh: Mesh, n: int, seed: int = 0) -> np.ndarray:
    """n points (n, 3) uniformly distributed over the mesh's area."""
    tri = mesh.vertices[mesh.faces]
    area = _triangle_areas(mesh)
    total = area.sum()
    if not total > 0:
        raise NeuralsurfError("cannot sample a mesh with zero surface area")
    rng = np.random.default_rng(seed)
    face = np.minimum(np.searchsorted(np.cumsum(area) / total, rng.random(n)), len(area) - 1)
    u, v = rng.random((2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[face]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


@dataclass
class GeometryMetrics:
    """Surface metrics of a predicted mesh against a ground truth, in the meshes' units."""

    accuracy: float
    """Mean distance from predicted-surface samples to the ground truth."""
    completeness: float
    """Mean distance from ground-truth samples (or GT points) to the predicted mesh."""
    chamfer: float
    """(accuracy + completeness) / 2."""
    precision: float
    """Fraction of predicted samples within tau of the ground truth."""
    recall: float
    """Fraction of ground-truth samples within tau of the prediction."""
    fscore: float
    """Harmonic mean of precision and recall (0 when both are 0)."""
    tau: float
    max_dist: float | None
    n_pred: int
    """Predicted samples evaluated (after culling)."""
    n_gt: int
    """Ground-truth samples evaluated (after culling)."""
    n_pred_excluded: int
    """Predicted samples farther than max_dist, left out of accuracy."""
    n_gt_excluded: int
    """Ground-truth samples farther than max_dist, left out of completeness."""

    def as_dict(self) -> dict:
        return asdict(self)


def _mean_within(d: np.ndarray, max_dist: float | None, what: str) -> tuple[float, int]:
    if max_dist is None:
        return float(d.mean()), 0
    kept = d[d <= max_dist]
    if kept.size == 0:
        raise NeuralsurfError(
            f"every {what} sample is farther than max_dist={max_dist} from the other surface: "
            "are both meshes in the same coordinates and units?"
        )
    return float(kept.mean()), int(d.size - kept.size)


def surface_distances(
    pred: Mesh,
    gt: Mesh | PointCloud | np.ndarray,
    samples: int = 200_000,
    max_dist: float | None = None,
    seed: int = 0,
    keep: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The distances :func:`evaluate_geometry` measures: of ``pred``'s surface samples to ``gt``
    and of ``gt``'s samples to ``pred`` (same arguments), and the predicted samples themselves.
    Returns (d_pred (P,), d_gt (G,), pred_points (P, 3))."""
    if len(pred.faces) == 0:
        raise NeuralsurfError("the predicted mesh has no faces")
    rng = np.random.default_rng(seed)
    pred_pts = sample_surface(pred, samples, int(rng.integers(2**32)))
    if isinstance(gt, Mesh):
        gt_pts = sample_surface(gt, samples, int(rng.integers(2**32)))
    else:
        gt_pts = gt.points if isinstance(gt, PointCloud) else np.asarray(gt, np.float64)
        if len(gt_pts) > samples:
            gt_pts = gt_pts[rng.choice(len(gt_pts), samples, replace=False)]
    if keep is not None:
        pred_pts, gt_pts = pred_pts[keep(pred_pts)], gt_pts[keep(gt_pts)]
    for pts, what in ((pred_pts, "predicted"), (gt_pts, "ground-truth")):
        if len(pts) == 0:
            raise NeuralsurfError(f"no {what} surface samples left to evaluate after culling")
    if isinstance(gt, Mesh):
        d_pred = point_to_mesh_distance(pred_pts, gt, max_dist)
    else:
        d_pred = cKDTree(gt_pts).query(pred_pts, workers=-1)[0]
    d_gt = point_to_mesh_distance(gt_pts, pred, max_dist)
    return d_pred, d_gt, pred_pts


def evaluate_geometry(
    pred: Mesh,
    gt: Mesh | PointCloud | np.ndarray,
    tau: float = 0.01,
    samples: int = 200_000,
    max_dist: float | None = None,
    seed: int = 0,
    keep: Callable[[np.ndarray], np.ndarray] | None = None,
) -> GeometryMetrics:
    """Accuracy, completeness, Chamfer distance and F-score at ``tau`` of ``pred`` against ``gt``.

    ``samples`` points are drawn area-uniformly on each mesh; pred->gt distances are exact
    point-to-triangle distances, or nearest-GT-point distances when ``gt`` is a point cloud
    ((P, 3) array or :class:`PointCloud`), whose points are then used directly as the GT
    samples (a seeded random subset of ``samples`` of them when there are more).
    ``keep(points (P, 3)) -> (P,) bool`` drops samples of both surfaces before measuring (e.g.
    parts no camera saw). With ``max_dist`` (DTU style), distances above it are left out of
    accuracy and completeness (outliers and missing regions stop dominating the means);
    precision and recall always count every sample, a far one being a miss.
    """
    # Distances up to the search bound are exact, beyond it only known to be larger: the bound
    # must cover tau too, or a far sample would count as within tau.
    bound = None if max_dist is None else max(max_dist, tau)
    d_pred, d_gt, _ = surface_distances(pred, gt, samples, bound, seed, keep)
    accuracy, pred_out = _mean_within(d_pred, max_dist, "predicted")
    completeness, gt_out = _mean_within(d_gt, max_dist, "ground-truth")
    precision = float(np.mean(d_pred < tau))
    recall = float(np.mean(d_gt < tau))
    fscore = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return GeometryMetrics(
        accuracy=accuracy,
        completeness=completeness,
        chamfer=0.5 * (accuracy + completeness),
        precision=precision,
        recall=recall,
        fscore=fscore,
        tau=float(tau),
        max_dist=None if max_dist is None else float(max_dist),
        n_pred=len(d_pred),
        n_gt=len(d_gt),
        n_pred_excluded=pred_out,
        n_gt_excluded=gt_out,
    )


def cull_points(
    points: np.ndarray,
    K: np.ndarray | torch.Tensor,
    c2w: np.ndarray | torch.Tensor,
    width: int,
    height: int,
    masks: np.ndarray | torch.Tensor | None = None,
    distortion: np.ndarray | torch.Tensor | None = None,
) -> np.ndarray:
    """Which points (P, 3) the cameras saw: (P,) bool.

    K: (N, 3, 3) pixel intrinsics; c2w: (N, 4, 4) OpenCV camera-to-world, in the points'
    frame; masks: (N, H, W) bool; distortion: (N, 6) as in :func:`project`. A point is kept
    when it is in front of at least one camera and inside its image; with masks it must also
    fall inside the mask of *every* view whose image it is in (the visual hull: a silhouette
    mask covers the object in every view, so a surface point on the background of any view
    is not part of the object). Occlusion is not tested.
    """
    pts = torch.as_tensor(np.asarray(points), dtype=torch.float64).reshape(-1, 3)
    K = torch.as_tensor(K, dtype=torch.float64)
    c2w = torch.as_tensor(c2w, dtype=torch.float64)
    seen = torch.zeros(len(pts), dtype=torch.bool)
    off_mask = torch.zeros(len(pts), dtype=torch.bool)
    for i in range(len(K)):
        dist = None if distortion is None else torch.as_tensor(distortion[i], dtype=torch.float64)
        uv, z = project(pts, K[i], c2w[i], dist)
        u, v = uv[:, 0], uv[:, 1]
        inside = (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        seen |= inside
        if masks is not None:
            m = torch.as_tensor(np.asarray(masks[i]), dtype=torch.bool)
            col = u[inside].long().clamp(0, width - 1)
            row = v[inside].long().clamp(0, height - 1)
            off_mask[inside] |= ~m[row, col]
    return (seen & ~off_mask).numpy()
