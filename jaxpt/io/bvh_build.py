"""Binned-SAH BVH build on the host (numpy only, no JAX here).

The tree is built breadth first: every level processes *all* nodes that still need a split
at once, with vectorised numpy (segmented reductions for bounds, one ``bincount`` plus six
``minimum.at``/``maximum.at`` for the bins of every node of the level, and a stable
counting partition by ``cumsum``).  There is no per-triangle or per-node Python loop, so the
build costs O(F) numpy work per level and about log2(F / 4) levels.

Split rule (as pbrt-v4's ``BVHAggregate::buildRecursive`` with SAH): bin the primitive
bounding-box centroids into ``n_bins`` bins along the axis of largest centroid extent,
take the cheapest of the ``n_bins - 1`` bin boundaries by
``count_below * area_below + count_above * area_above``.  Nodes with at most ``max_leaf``
triangles become leaves (the default, 1, is what the device layout of ``jaxpt.kernels.bvh`` takes);
nodes of two triangles are split one each side without binning.  Nodes whose centroids all
coincide (duplicated triangles) are split in the middle of their (arbitrary) order.  If SAH
splits would make the tree deeper than ``max_depth`` (the traversal stack size), the subtree
switches to object-median splits (sorted by centroid on the largest axis), which bound its
remaining depth by ceil(log2(n / max_leaf)).

Output is pbrt-v4's depth-first ``LinearBVHNode`` layout: node 0 is the root, the first
child of an interior node ``i`` is ``i + 1`` and its second child is ``offset[i]``; a leaf
holds triangles ``offset[i] : offset[i] + count[i]`` of the reordered triangle list, and
``prim_order[j]`` is the original index of reordered triangle ``j``.

All bounds are computed from the float32-rounded vertices (the device's triangles), and
min/max are exact, so every node box contains its triangles exactly in float32.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BVH:
    """A flattened BVH (N nodes over F triangles).

    bounds_min, bounds_max (N, 3) float32; offset, count, axis (N,) int32;
    prim_order (F,) int64; max_depth: depth of the deepest leaf (root = 0), which bounds
    the traversal stack use; max_leaf_size: the largest ``count``.
    """

    bounds_min: np.ndarray
    bounds_max: np.ndarray
    offset: np.ndarray
    count: np.ndarray
    axis: np.ndarray
    prim_order: np.ndarray
    max_depth: int
    max_leaf_size: int

    @property
    def n_nodes(self) -> int:
        return len(self.offset)

    def node_arrays(self, index_dtype=np.int64):
        """(bounds_min, bounds_max) as float32 and (offset, count) as ``index_dtype``: what a
        device layout is packed from."""
        return (np.asarray(self.bounds_min, np.float32), np.asarray(self.bounds_max, np.float32),
                np.asarray(self.offset, index_dtype), np.asarray(self.count, index_dtype))

    def reorder(self, tri_vertices: np.ndarray) -> np.ndarray:
        """(F, 3, 3) float32 triangles in the BVH's leaf order."""
        return np.asarray(tri_vertices, np.float32)[self.prim_order]


def _seg_min_max(vals, seg, k):
    """Per-segment min and max of the columns of ``vals`` (n, c): two (k, c) arrays."""
    c = vals.shape[1]
    mn = np.full((c, k), np.inf, np.float32)
    mx = np.full((c, k), -np.inf, np.float32)
    for j in range(c):
        np.minimum.at(mn[j], seg, vals[:, j])
        np.maximum.at(mx[j], seg, vals[:, j])
    return mn.T, mx.T


def _half_area(dx, dy, dz):
    return dx * dy + dy * dz + dz * dx


def build_bvh(tri_vertices, max_leaf: int = 1, n_bins: int = 16, max_depth: int = 64) -> BVH:
    """Build a binned-SAH BVH over ``tri_vertices`` (F, 3, 3) (see the module docstring).

    ``max_depth`` is the traversal stack size the tree must respect (every leaf depth is
    below it).  Raises ValueError for an empty or non-finite input.
    """
    tv = np.asarray(tri_vertices, np.float32)
    if tv.ndim != 3 or tv.shape[1:] != (3, 3):
        raise ValueError(f"tri_vertices must have shape (F, 3, 3), got {tv.shape}")
    F = tv.shape[0]
    if F == 0:
        raise ValueError("cannot build a BVH over zero triangles")
    if not np.all(np.isfinite(tv)):
        raise ValueError("triangle vertices must be finite")
    if max_leaf < 1 or n_bins < 2:
        raise ValueError("max_leaf must be >= 1 and n_bins >= 2")
    max_leaf = int(max_leaf)
    B = int(n_bins)

    lo_all = tv.min(axis=1)
    hi_all = tv.max(axis=1)
    # Compact working rows of the primitives still to be split, in position order:
    # centroid(3) lo(3) hi(3); Pc their original indices.
    Wc = np.concatenate([0.5 * lo_all + 0.5 * hi_all, lo_all, hi_all], axis=1)
    Pc = np.arange(F, dtype=np.int64)
    perm = np.empty(F, np.int64)

    # Node records, appended in batches (ids consecutive).
    n_bmin = [lo_all.min(0, keepdims=True)]
    n_bmax = [hi_all.max(0, keepdims=True)]
    n_cnt = [np.array([F], np.int64)]
    n_start = [np.zeros(1, np.int64)]
    del lo_all, hi_all
    batches = []  # (parent ids, axis) per level; left child of parent j = first id + 2j
    next_id = 1
    if F <= max_leaf:
        perm[:] = Pc
        seg_node = np.zeros(0, np.int64)
    else:
        seg_node = np.zeros(1, np.int64)
    seg_cnt = np.array([F], np.int64)
    seg_gstart = np.zeros(1, np.int64)
    depth = 0
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        while len(seg_node):
            k = len(seg_node)
            tot = len(Pc)
            first = np.cumsum(seg_cnt) - seg_cnt
            seg_of = np.repeat(np.arange(k), seg_cnt)
            rank = np.arange(tot) - first[seg_of]
            cb_min, cb_max = _seg_min_max(Wc[:, 0:3], seg_of, k)
            ext = cb_max - cb_min
            axis = np.argmax(ext, axis=1)
            ar = np.arange(k)
            e = ext[ar, axis].astype(np.float64)
            scale = (B / e).astype(np.float32)
            # Two triangles have one split (one each side): the median rule, without bins.
            good = (e > 0) & np.isfinite(scale) & (seg_cnt > 2)
            need = np.ceil(np.log2(seg_cnt / max_leaf)).astype(np.int64)
            forced = good & (depth + need + 1 >= max_depth)
            sah = good & ~forced

            a_p = axis[seg_of]
            cax = np.take(Wc.reshape(-1), np.arange(0, 9 * tot, 9) + a_p)
            if forced.any():  # object median: sort those segments' prims by centroid
                sel = np.flatnonzero(forced[seg_of])
                order = sel[np.lexsort((cax[sel], seg_of[sel]))]
                Wc[sel] = Wc[order]
                Pc[sel] = Pc[order]
                cax[sel] = cax[order]
            left = rank < (seg_cnt // 2)[seg_of]  # median rule (forced / coincident)

            child_bmin = np.full((2 * k, 3), np.inf, np.float32)
            child_bmax = np.full((2 * k, 3), -np.inf, np.float32)
            if sah.any():
                all_sah = bool(sah.all())
                ps = slice(None) if all_sah else np.flatnonzero(sah[seg_of])
                s_ids = ar if all_sah else np.flatnonzero(sah)
                kS = len(s_ids)
                loc = np.zeros(k, np.int64)
                loc[s_ids] = np.arange(kS)
                sg = seg_of[ps]
                b = ((cax[ps] - cb_min[sg, a_p[ps]]) * scale[sg]).astype(np.int64)
                np.clip(b, 0, B - 1, out=b)
                key = b * kS + loc[sg]  # bins laid out (B, kS)
                cnts = np.bincount(key, minlength=kS * B).reshape(B, kS)
                w = Wc[ps]
                bmin = np.full((3, B * kS), np.inf, np.float32)
                bmax = np.full((3, B * kS), -np.inf, np.float32)
                for j in range(3):
                    np.minimum.at(bmin[j], key, w[:, 3 + j])
                    np.maximum.at(bmax[j], key, w[:, 6 + j])
                bmin = bmin.reshape(3, B, kS)
                bmax = bmax.reshape(3, B, kS)
                pmin = np.minimum.accumulate(bmin, axis=1)
                pmax = np.maximum.accumulate(bmax, axis=1)
                smin = np.minimum.accumulate(bmin[:, ::-1], axis=1)[:, ::-1]
                smax = np.maximum.accumulate(bmax[:, ::-1], axis=1)[:, ::-1]
                cL = np.cumsum(cnts, axis=0)[:-1]
                cR = seg_cnt[s_ids][None, :] - cL
                dL = pmax[:, :-1] - pmin[:, :-1]
                dR = smax[:, 1:] - smin[:, 1:]
                aL = np.where(cL > 0, _half_area(dL[0], dL[1], dL[2]), 0.0)
                aR = np.where(cR > 0, _half_area(dR[0], dR[1], dR[2]), 0.0)
                cost = cL * aL + cR * aR
                cost = np.where((cL > 0) & (cR > 0) & np.isfinite(cost), cost, np.inf)
                best = np.argmin(cost, axis=0)
                # (e > 0 puts the extreme centroids in bins 0 and B-1: a valid split exists.)
                if all_sah:
                    left = b <= best[sg]
                else:
                    left[ps] = b <= best[loc[sg]]
                child_bmin[2 * s_ids] = pmin[:, best, np.arange(kS)].T
                child_bmax[2 * s_ids] = pmax[:, best, np.arange(kS)].T
                child_bmin[2 * s_ids + 1] = smin[:, best + 1, np.arange(kS)].T
                child_bmax[2 * s_ids + 1] = smax[:, best + 1, np.arange(kS)].T

            # Stable partition of every segment: left part first, then right part.
            csum = np.cumsum(left) - left
            rank_l = csum - csum[first][seg_of]
            nL = np.bincount(seg_of, weights=left, minlength=k).astype(np.int64)
            nR = seg_cnt - nL
            newpos = first[seg_of] + np.where(left, rank_l, nL[seg_of] + rank - rank_l)
            order = np.empty(tot, np.int64)
            order[newpos] = np.arange(tot)
            child_of = 2 * seg_of[order] + ~left[order]  # child index at each new position

            med = ~sah
            if med.any():  # bounds of median-split children from their primitives
                sel = np.flatnonzero(med[seg_of[order]])
                mn, mx = _seg_min_max(Wc[order[sel], 3:6], child_of[sel], 2 * k)
                child_bmin[med.repeat(2)] = mn[med.repeat(2)]
                _, mx = _seg_min_max(Wc[order[sel], 6:9], child_of[sel], 2 * k)
                child_bmax[med.repeat(2)] = mx[med.repeat(2)]

            c_cnt = np.empty(2 * k, np.int64)
            c_cnt[0::2] = nL
            c_cnt[1::2] = nR
            assert c_cnt.min() > 0
            c_gstart = np.empty(2 * k, np.int64)
            c_gstart[0::2] = seg_gstart
            c_gstart[1::2] = seg_gstart + nL
            batches.append((seg_node, np.where(forced | sah, axis, 0)))
            c_ids = next_id + np.arange(2 * k)
            next_id += 2 * k
            n_bmin.append(child_bmin)
            n_bmax.append(child_bmax)
            n_cnt.append(c_cnt)
            n_start.append(c_gstart)

            c_leaf = c_cnt <= max_leaf
            c_first = np.cumsum(c_cnt) - c_cnt
            leafpos = c_leaf[child_of]
            if leafpos.any():
                lp = np.flatnonzero(leafpos)
                ch = child_of[lp]
                perm[c_gstart[ch] + (lp - c_first[ch])] = Pc[order[lp]]
                keep = order[~leafpos]
            else:
                keep = order
            Wc = np.take(Wc, keep, axis=0)
            Pc = np.take(Pc, keep)
            inner = ~c_leaf
            seg_node = c_ids[inner]
            seg_cnt = c_cnt[inner]
            seg_gstart = c_gstart[inner]
            depth += 1

    N = next_id
    bmin = np.concatenate(n_bmin)
    bmax = np.concatenate(n_bmax)
    cnt = np.concatenate(n_cnt)
    start = np.concatenate(n_start)
    left_child = np.full(N, -1, np.int64)
    axis_all = np.zeros(N, np.int64)
    base = 1
    for parents, ax in batches:
        left_child[parents] = base + 2 * np.arange(len(parents))
        axis_all[parents] = ax
        base += 2 * len(parents)
    leaf = left_child < 0
    size = np.ones(N, np.int64)
    for parents, _ in reversed(batches):
        lc = left_child[parents]
        size[parents] = 1 + size[lc] + size[lc + 1]
    dfs = np.zeros(N, np.int64)
    ndepth = np.zeros(N, np.int64)
    for parents, _ in batches:
        lc = left_child[parents]
        dfs[lc] = dfs[parents] + 1
        dfs[lc + 1] = dfs[parents] + 1 + size[lc]
        ndepth[lc] = ndepth[lc + 1] = ndepth[parents] + 1

    out_off = np.where(leaf, start, 0)
    interior = np.flatnonzero(~leaf)
    out_off[interior] = dfs[left_child[interior] + 1]
    o_bmin = np.empty((N, 3), np.float32)
    o_bmax = np.empty((N, 3), np.float32)
    o_off = np.empty(N, np.int32)
    o_cnt = np.empty(N, np.int32)
    o_axis = np.empty(N, np.int32)
    o_bmin[dfs] = bmin
    o_bmax[dfs] = bmax
    o_off[dfs] = out_off
    o_cnt[dfs] = np.where(leaf, cnt, 0)
    o_axis[dfs] = axis_all
    return BVH(
        bounds_min=o_bmin,
        bounds_max=o_bmax,
        offset=o_off,
        count=o_cnt,
        axis=o_axis,
        prim_order=perm,
        max_depth=int(ndepth.max()),
        max_leaf_size=int(cnt[leaf].max()),
    )


def check_bvh(bvh: BVH, tri_vertices) -> None:
    """Assert the structural invariants of ``bvh`` (for tests; O(N) Python-free checks)."""
    tv = bvh.reorder(tri_vertices)
    F, N = len(tv), bvh.n_nodes
    leaf = bvh.count > 0
    assert np.array_equal(np.sort(bvh.prim_order), np.arange(F))
    assert bvh.count[leaf].sum() == F
    o = bvh.offset[leaf].astype(np.int64)
    srt = np.argsort(o)
    assert o[srt][0] == 0 and np.all(o[srt][1:] == (o + bvh.count[leaf])[srt][:-1])
    inner = np.flatnonzero(~leaf)
    assert np.all(bvh.offset[inner] > inner + 1) and np.all(bvh.offset[inner] < N)
    for child in (inner + 1, bvh.offset[inner]):
        assert np.all(bvh.bounds_min[child] >= bvh.bounds_min[inner])
        assert np.all(bvh.bounds_max[child] <= bvh.bounds_max[inner])
    lid = np.flatnonzero(leaf)
    owner = np.repeat(lid, bvh.count[lid])
    prim = np.concatenate([np.arange(a, a + n) for a, n in zip(bvh.offset[lid], bvh.count[lid], strict=True)])
    assert np.all(tv[prim].min(1) >= bvh.bounds_min[owner])
    assert np.all(tv[prim].max(1) <= bvh.bounds_max[owner])
