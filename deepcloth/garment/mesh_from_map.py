"""UV maps -> garment mesh: triangulate the masked texel grid and stitch it across atlas seams.

Vertices of the grid mesh are *entries*: each texel of the mask (on the body atlas: a body point of
one UV island) and each gutter entry of the raster (a texel just outside an island, snapped to the
closest point of the island border, i.e. a point on a body seam, with the value of its masked
neighbours). Each island is triangulated on its own (2 triangles per full 2x2 block of entries,
1 for a block of 3, diagonal the shorter one on the decoded T-pose garment, or on the body without
its distances), so its mesh reaches the island border.
Across a seam the two sides then run along the same body curve with different samples; the
stitcher merges entries that fall on the same body point and inserts every seam vertex of one side
into the facing boundary edge of the other (T-junction removal), so the sides share their edges
and the garment has no tear along a UV island border. Last, the hem strip carries the garment's
own edges (hems, cuffs, openings) half a texel past the last masked texels, where on average the
true edge lies.

The triangulation depends on the mask, the layout and the garment's own T-pose distance map, never
on the pose: ``MapMesh`` is built once per garment and ``positions()`` evaluates it for any frame,
so vertex ``i`` is the same garment point over a whole animation.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order
from scipy.spatial import cKDTree

from deepcloth.errors import ConfigError, InputError
from deepcloth.garment.layout import BodyAtlasLayout, texel_uv
from deepcloth.garment.maps import GarmentMaps, maps_layout, root_joint
from deepcloth.garment.masks import mask_from_field
from deepcloth.garment.metrics import texel_spacing_at
from deepcloth.geometry import (
    boundary_edges,
    boundary_loops,
    closest_points,
    components,
    edge_manifold_faces,
    edges,
    taubin_smooth,
)

_OFFSETS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


@dataclass
class MapMesh:
    """A fixed triangulation of a mask on a layout; evaluate it with :meth:`positions`."""

    faces: np.ndarray
    """(M, 3) int64 triangles over the output vertices."""
    uv: np.ndarray
    """(N, 2) UV coordinate of each output vertex."""
    value_matrix: sp.csr_matrix
    """(E, R*R) entry value = this @ flattened map (gutter entries average masked neighbours)."""
    average: sp.csr_matrix
    """(N, E) output vertex = mean of the entries merged into it."""
    entry_face: np.ndarray
    """(E,) body triangle of each entry (body atlas)."""
    entry_bary: np.ndarray
    """(E, 3) barycentrics of each entry."""
    layout: str
    resolution: int
    seam_vertex: np.ndarray
    """(N,) bool: the vertex lies on a body seam (a stitched gutter entry)."""
    hem_vertex: np.ndarray
    """(N,) bool: the vertex carries the garment's own edge past its last masked texel
    (:data:`HEM_STEP`, the hem strip)."""

    def positions(
        self,
        values: np.ndarray,
        layout,
        body_vertices: np.ndarray | None = None,
        *,
        mode: str = "tpose",
        root: np.ndarray | None = None,
    ) -> np.ndarray:
        """Vertex positions (…, N, 3) from a map ``values`` (…, R, R, C).

        Body atlas: ``mode='tpose'``: body point + distance * normal (C = 1); ``mode='shift'``:
        body point + frame @ shift (C = 3). Cylinder: the stored position + ``root`` (C = 3)."""
        r = self.resolution
        vals = np.asarray(values, dtype=np.float64)
        batch = vals.shape[:-3]
        c = vals.shape[-1]
        flat = vals.reshape((-1, r * r, c))
        ev = np.stack([self.value_matrix @ f for f in flat])  # (B, E, C)
        if self.layout == "cylinder":
            rt = np.zeros(3) if root is None else np.asarray(root, dtype=np.float64)
            rt = np.broadcast_to(rt, batch + (3,)).reshape(-1, 3)
            ep = ev[..., :3] + rt[:, None, :]
        else:
            if body_vertices is None:
                raise ConfigError("Decoding a body-atlas map needs the body vertices.")
            bv = np.asarray(body_vertices, dtype=np.float64)
            bv = np.broadcast_to(bv, batch + bv.shape[-2:]).reshape((-1,) + bv.shape[-2:])
            pts, frames = layout.surface(bv, self.entry_face, self.entry_bary)
            if mode == "tpose":
                ep = pts + ev[..., :1] * frames[..., 2]
            elif mode == "shift":
                ep = pts + np.einsum("bnij,bnj->bni", frames, ev[..., :3])
            else:
                raise ConfigError(f"Unknown decode mode {mode!r}; use 'tpose' or 'shift'.")
        out = np.stack([self.average @ e for e in ep])
        return out.reshape(batch + out.shape[-2:])

    def texel_vertices(self) -> np.ndarray:
        """(R*R,) the output vertex each masked texel's own entry ended in (-1 for texels outside
        the mask or whose entry no triangle kept): the inverse of :meth:`positions` at the texels,
        used to read a posed copy of this mesh back into a shift map."""
        r = self.resolution
        vm = self.value_matrix.tocsr()
        nnz = np.diff(vm.indptr)
        single = np.nonzero(nnz == 1)[0]
        cols = vm.indices[vm.indptr[single]]
        ones = vm.data[vm.indptr[single]] == 1.0
        single, cols = single[ones], cols[ones]
        # texel entries come before gutter entries: the first entry naming a texel is its own
        entry_of = np.full(r * r, -1, dtype=np.int64)
        order = np.argsort(single, kind="stable")[::-1]
        entry_of[cols[order]] = single[order]
        avg = self.average.tocsc()
        has = np.diff(avg.indptr) > 0
        vertex_of_entry = np.full(avg.shape[1], -1, dtype=np.int64)
        vertex_of_entry[has] = avg.indices[avg.indptr[:-1][has]]
        out = np.full(r * r, -1, dtype=np.int64)
        ok = entry_of >= 0
        out[ok] = vertex_of_entry[entry_of[ok]]
        return out


# --------------------------------------------------------------------------------------------


def _entries(mask, ras, layout):
    """Entries of a mask: (flat texel, island, face, bary, value matrix rows)."""
    r = ras.resolution
    valid = ras.valid
    m = np.asarray(mask, dtype=bool) & valid
    cov = np.nonzero(m.reshape(-1))[0]
    isl_flat = ras.island.reshape(-1)
    rows_t, rows_i, rows_f, rows_b = [cov], [isl_flat[cov]], [ras.face.reshape(-1)[cov]], [ras.bary.reshape(-1, 3)[cov]]
    vm_r, vm_c, vm_w = [np.arange(len(cov))], [cov], [np.ones(len(cov))]
    n = len(cov)
    if len(ras.gutter_texel):
        gt, gi = ras.gutter_texel, ras.gutter_island
        gr, gc = gt // r, gt % r
        nb_cols, nb_ok = [], []
        for di, dj in _OFFSETS:
            rr, cc = gr + di, gc + dj
            inb = (rr >= 0) & (rr < r) & (cc >= 0) & (cc < r)
            fl = np.where(inb, np.clip(rr, 0, r - 1) * r + np.clip(cc, 0, r - 1), 0)
            ok = inb & (isl_flat[fl] == gi) & m.reshape(-1)[fl]
            nb_cols.append(fl)
            nb_ok.append(ok)
        nb_cols = np.stack(nb_cols, 1)
        nb_ok = np.stack(nb_ok, 1)
        cnt = nb_ok.sum(1)
        keep = np.nonzero(cnt > 0)[0]
        ids = n + np.arange(len(keep))
        kk, jj = np.nonzero(nb_ok[keep])
        vm_r.append(ids[kk])
        vm_c.append(nb_cols[keep][kk, jj])
        vm_w.append(1.0 / cnt[keep][kk])
        rows_t.append(gt[keep])
        rows_i.append(gi[keep])
        rows_f.append(ras.gutter_face[keep])
        rows_b.append(ras.gutter_bary[keep])
        gutter = np.zeros(n + len(keep), dtype=bool)
        gutter[n:] = True
        n += len(keep)
    else:
        gutter = np.zeros(n, dtype=bool)
    vm = sp.csr_matrix((np.concatenate(vm_w), (np.concatenate(vm_r), np.concatenate(vm_c))), shape=(n, r * r))
    return (
        np.concatenate(rows_t),
        np.concatenate(rows_i),
        np.concatenate(rows_f),
        np.concatenate(rows_b, axis=0),
        vm,
        gutter,
    )


def _side_lengths(points, faces):
    """(M, 3) lengths of each triangle's sides (a-b, b-c, c-a) on ``points``."""
    return np.linalg.norm(points[faces] - points[np.roll(faces, -1, axis=1)], axis=-1)


def _grid_triangles(tex, isl, ref, r):
    """Triangles of each island's grid of entries (shorter diagonal on the points ``ref``)."""
    tris = []
    for island in np.unique(isl):
        sel = np.nonzero(isl == island)[0]
        g = np.full(r * r, -1, dtype=np.int64)
        g[tex[sel]] = sel
        g = g.reshape(r, r)
        a, b, c, d = g[:-1, :-1].ravel(), g[:-1, 1:].ravel(), g[1:, :-1].ravel(), g[1:, 1:].ravel()
        pa, pb, pc, pd = a >= 0, b >= 0, c >= 0, d >= 0
        full = pa & pb & pc & pd
        if full.any():
            A, B, C, D = a[full], b[full], c[full], d[full]
            ad = np.linalg.norm(ref[A] - ref[D], axis=1)
            bc = np.linalg.norm(ref[B] - ref[C], axis=1)
            use_ad = ad <= bc
            tris.append(np.where(use_ad[:, None], np.stack([A, C, D], 1), np.stack([A, C, B], 1)))
            tris.append(np.where(use_ad[:, None], np.stack([A, D, B], 1), np.stack([B, C, D], 1)))
        three = (pa.astype(int) + pb + pc + pd) == 3
        for miss, tri in ((~pa, (b, c, d)), (~pb, (a, c, d)), (~pc, (a, d, b)), (~pd, (a, c, b))):
            s = three & miss
            if s.any():
                tris.append(np.stack([t[s] for t in tri], 1))
    if not tris:
        return np.zeros((0, 3), dtype=np.int64)
    return np.concatenate(tris).astype(np.int64)


def _orient_islands(faces, isl, ref, nrm):
    """Wind every island's triangles so they face along the body normal. All triangles of the grid
    have the same winding in texel space, so one decision per island (the area-weighted vote of its
    triangles) keeps it consistent; deciding per triangle would flip the slivers next to the seam,
    where gutter entries snapped onto the island border can fold over in 3D."""
    if len(faces) == 0:
        return faces
    tri_n = np.cross(ref[faces[:, 1]] - ref[faces[:, 0]], ref[faces[:, 2]] - ref[faces[:, 0]])
    vote = np.sum(tri_n * nrm[faces].sum(1), axis=1)
    fi = isl[faces[:, 0]]
    score = np.bincount(fi, weights=vote, minlength=int(isl.max()) + 1)
    flip = score[fi] < 0
    out = faces.copy()
    out[flip] = out[flip][:, [0, 2, 1]]
    return out


def _split_pinches(faces, n):
    """Give each fan of triangles around a vertex its own vertex: where the mask touches itself
    diagonally (two texel blocks sharing one corner) the surfaces meet at a single vertex, which
    makes the boundary pass through it twice. Returns (faces, (N',) source vertex of each vertex);
    positions are unchanged (a copy evaluates like its source)."""
    if len(faces) == 0:
        return faces, np.arange(n)
    m = len(faces)
    corner = np.arange(3 * m).reshape(m, 3)
    # corners (face, k) of the same vertex are joined through every edge their faces share
    he = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    hc = np.concatenate([corner[:, [0, 1]], corner[:, [1, 2]], corner[:, [2, 0]]])
    key = np.sort(he, axis=1)
    swap = he[:, 0] > he[:, 1]
    hc = np.where(swap[:, None], hc[:, ::-1], hc)  # hc[:, 0] is the corner of key[:, 0]
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, hc = key[order], hc[order]
    same = np.all(key[1:] == key[:-1], axis=1)
    i = np.nonzero(same)[0]
    links = np.concatenate([np.stack([hc[i, 0], hc[i + 1, 0]], 1), np.stack([hc[i, 1], hc[i + 1, 1]], 1)])
    _, lab = components(3 * m, edge_index=links)
    lab_v = np.zeros(lab.max() + 1, dtype=np.int64)
    lab_v[lab] = faces.reshape(-1)
    per_vertex = np.bincount(lab_v, minlength=n)
    if (per_vertex <= 1).all():
        return faces, np.arange(n)
    # the first fan of each vertex keeps its index, the others get new ones
    uniq_lab, first = np.unique(lab, return_index=True)
    src_of_lab = lab_v[uniq_lab]
    order = np.argsort(first, kind="stable")
    seen = np.zeros(n, dtype=bool)
    new_index = np.empty(len(uniq_lab), dtype=np.int64)
    extra = []
    for j in order:
        v = src_of_lab[j]
        if not seen[v]:
            seen[v] = True
            new_index[j] = v
        else:
            new_index[j] = n + len(extra)
            extra.append(v)
    pos = np.searchsorted(uniq_lab, lab)
    out = new_index[pos].reshape(m, 3)
    src = np.concatenate([np.arange(n), np.asarray(extra, dtype=np.int64)])
    return out, src


def _consistent_winding(faces):
    """Flip triangles so that every interior edge is run through in opposite directions by its two
    triangles (a breadth-first walk over each connected piece); each piece keeps the winding most of
    its triangles had (they face along the body normal)."""
    m = len(faces)
    if m == 0:
        return faces
    he = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    fid = np.tile(np.arange(m), 3)
    key = np.sort(he, axis=1)
    fwd = he[:, 0] < he[:, 1]
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, fid, fwd = key[order], fid[order], fwd[order]
    i = np.nonzero(np.all(key[1:] == key[:-1], axis=1))[0]
    if len(i) == 0:
        return faces
    a, b, same = fid[i], fid[i + 1], (fwd[i] == fwd[i + 1]).astype(np.int8)
    g = sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(m, m)).tocsr()
    g = g + g.T
    par = {}
    for x, y, s in zip(a.tolist(), b.tolist(), same.tolist()):
        par[(x, y)] = s
        par[(y, x)] = s
    flip = np.zeros(m, dtype=np.int8)
    done = np.zeros(m, dtype=bool)
    out = faces.copy()
    for start in range(m):
        if done[start]:
            continue
        nodes, pred = breadth_first_order(g, start, directed=False, return_predecessors=True)
        for v in nodes[1:].tolist():
            flip[v] = flip[pred[v]] ^ par[(pred[v], v)]
        done[nodes] = True
        if flip[nodes].sum() * 2 > len(nodes):  # keep the majority's winding
            flip[nodes] ^= 1
    f = flip.astype(bool)
    out[f] = out[f][:, [0, 2, 1]]
    return out


def _clean(faces):
    f = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    if len(f) == 0:
        return f
    _, keep = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    return f[np.sort(keep)]


def _stitch(faces, ref, seam, h):
    """Merge coincident seam entries and remove T-junctions along seams; returns (faces, rep)."""
    n = len(ref)
    rep = np.arange(n)
    si = np.nonzero(seam)[0]
    if len(si) < 2 or len(faces) == 0:
        return faces, rep
    tol = 0.3 * h
    pairs = cKDTree(ref[si]).query_pairs(0.25 * h, output_type="ndarray")
    if len(pairs):
        _, lab = components(n, edge_index=si[pairs])
        first = np.full(lab.max() + 1, n)
        np.minimum.at(first, lab, np.arange(n))
        rep = first[lab]
    faces = _clean(rep[faces])
    for _ in range(8):
        be = boundary_edges(faces)
        if len(be) == 0:
            break
        on_seam = seam[be[:, 0]] & seam[be[:, 1]]
        be = be[on_seam]
        used = np.unique(faces)
        bverts = used[seam[used]]
        if len(be) == 0 or len(bverts) < 3:
            break
        tree = cKDTree(ref[bverts])
        p, q = ref[be[:, 0]], ref[be[:, 1]]
        mid, half = 0.5 * (p + q), 0.5 * np.linalg.norm(q - p, axis=1)
        cands = tree.query_ball_point(mid, half + tol)
        # edge -> triangle holding it (boundary edges have exactly one)
        key = {}
        for fi, (a, b, c) in enumerate(faces):
            key[(a, b)] = (fi, c)
            key[(b, c)] = (fi, a)
            key[(c, a)] = (fi, b)
        split: dict[int, tuple[int, int, int, list[int]]] = {}
        for ei, cl in enumerate(cands):
            if not cl:
                continue
            a, b = be[ei]
            vs = bverts[np.asarray(cl)]
            vs = vs[(vs != a) & (vs != b)]
            if len(vs) == 0:
                continue
            ab = ref[b] - ref[a]
            l2 = float(ab @ ab)
            if l2 <= 0:
                continue
            t = (ref[vs] - ref[a]) @ ab / l2
            dist = np.linalg.norm(ref[vs] - (ref[a] + t[:, None] * ab), axis=1)
            ok = (t > 0.02) & (t < 0.98) & (dist < tol)
            if not ok.any():
                continue
            fi, c = key[(a, b)]
            if fi not in split:  # one edge per triangle and pass; the next pass takes the others
                split[fi] = (a, b, c, list(vs[ok][np.argsort(t[ok])]))
        if not split:
            break
        keep = np.ones(len(faces), dtype=bool)
        new = []
        for fi, (a, b, c, vs) in split.items():
            keep[fi] = False
            chain = [a] + vs + [b]
            new.extend([(chain[k], chain[k + 1], c) for k in range(len(chain) - 1)])
        faces = _clean(np.concatenate([faces[keep], np.asarray(new, dtype=np.int64)]))
    return faces, rep


def _close(faces, rep, ref, dec, px, seam, isl, h, hl, res):
    """After the stitch: keep two triangles per edge, close the gaps left across seams
    (:func:`_fill_seam_holes`) and wind the mesh consistently."""
    faces = faces[edge_manifold_faces(faces)]
    faces = _fill_seam_holes(faces, ref, dec, px, seam, _vertex_islands(rep, isl), h, hl, res)
    faces = faces[edge_manifold_faces(faces)]
    return _consistent_winding(faces)


def _vertex_islands(rep, isl):
    """(N, I) bool: the UV islands whose entries are merged into each representative entry."""
    m = sp.csr_matrix((np.ones(len(rep), dtype=bool), (rep, isl)), shape=(len(rep), int(isl.max()) + 1))
    return m


def _across_seam(lp, ref, px, vert_isl, h):
    """Whether a boundary loop runs along both sides of a seam (a gap the stitch left), rather than
    along one side only (a garment opening that ends at a seam, as a trouser cuff at the ankle):
    its entries come from two UV islands, or from two far-apart stretches of one island's border
    (UV extent in texels well beyond the 3D extent in texels)."""
    if (np.asarray(vert_isl[lp].sum(0)).ravel() > 0).sum() >= 2:
        return True
    d3 = np.linalg.norm(ref[lp][:, None] - ref[lp][None], axis=-1).max() / h
    duv = np.linalg.norm(px[lp][:, None] - px[lp][None], axis=-1).max()
    return bool(duv > 2.0 * d3 + 2.0)


def _min_max_triangulation(d):
    """Triangles (as loop positions) of the polygon whose corner distances are ``d`` (n, n) that
    make the longest new edge as short as possible (ties: the shortest total), by dynamic
    programming over the polygon's diagonals; returns (triangles, longest edge)."""
    n = len(d)
    cost = np.zeros((n, n))
    total = np.zeros((n, n))
    best = np.zeros((n, n), dtype=np.int64)
    for span in range(2, n):
        for i in range(n - span):
            j = i + span
            k = np.arange(i + 1, j)
            c = np.maximum(cost[i, k], cost[k, j])
            t = total[i, k] + total[k, j]
            kk = int(np.lexsort((t, c))[0])
            edge = d[i, j] if span < n - 1 else 0.0  # the closing edge (0, n-1) is a loop edge
            cost[i, j] = max(c[kk], edge)
            total[i, j] = t[kk] + edge
            best[i, j] = k[kk]
    tris, stack = [], [(0, n - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        k = best[i, j]
        tris.append((i, k, j))
        stack.extend([(i, k), (k, j)])
    return tris, float(cost[0, n - 1])


def _fill_seam_holes(faces, ref, dec, px, seam, vert_isl, h0, hl, res):
    """Close the small holes the stitch leaves where a seam turns a corner, where two sides of a
    seam were left apart or where the mask misses a texel or two inside an island: boundary loops
    of at most 32 edges and 16 median texels ``h0`` of perimeter (``hl``: the local texel size of
    each entry, at least ``h0``)
    that run along both sides of a seam (:func:`_across_seam`), or that lie inside one island and
    span at most 3 texels of it, and that a triangulation with new edges of at most 2.5 texels
    closes (the one with the shortest longest edge). A loop that spans over half the layout
    (``res`` texels) in UV joins two distant parts of it: its new triangles must also stay within
    3 texels on the decoded T-pose garment ``dec`` (body point + the garment's distance along the
    normal), so a forearm seam whose sides sit at different distances off the body is not bridged.
    A garment's own openings (mask-border vertices, or the seam vertices of one side where the mask
    ends at a seam) stay open."""
    if len(faces) == 0:
        return faces
    e, cnt = edges(faces, counts=True)
    have = set(map(tuple, np.sort(e[cnt > 1], axis=1).tolist()))
    new = []
    for loop in boundary_loops(faces):
        lp = np.asarray(loop)
        if len(lp) > 32 or len(lp) < 3:
            continue
        h = float(np.max(hl[lp]))
        per = np.linalg.norm(ref[lp] - ref[np.roll(lp, -1)], axis=1).sum()
        if per > 16.0 * h0:
            continue
        if seam[lp].mean() >= 0.5:
            if not _across_seam(lp, ref, px, vert_isl, h):
                continue
        elif seam[lp].any() or np.ptp(px[lp], axis=0).max() > 3.0 or len(lp) > 12:
            continue  # a garment opening, not a texel or two the mask missed
        d = np.linalg.norm(ref[lp][:, None] - ref[lp][None], axis=-1)
        # a diagonal that two triangles of the mesh already hold would get a third one (the
        # second edge-manifold pass drops it); avoid those where a triangulation can
        free = d.copy()
        n = len(lp)
        for i in range(n):
            for j in range(i + 2, n - (i == 0)):
                if (min(lp[i], lp[j]), max(lp[i], lp[j])) in have:
                    free[i, j] = free[j, i] = np.inf
        tris, longest = _min_max_triangulation(free)
        if not np.isfinite(longest):  # the loop wraps a fold: fan from its most central corner
            k = int(np.argmin(d.max(1)))
            tris = [(k, (k + i) % n, (k + i + 1) % n) for i in range(1, n - 1)]
            longest = float(d[k].max())
        t = lp[np.asarray(tris)]
        off = max(float(np.linalg.norm(dec[t[:, a]] - dec[t[:, b]], axis=1).max()) for a, b in ((0, 1), (1, 2), (0, 2)))
        far = float(np.ptp(px[lp], axis=0).max()) > 0.5 * res
        if longest > 2.5 * h or (far and off > 3.0 * h):
            continue
        new.extend([(lp[a], lp[c], lp[b]) for a, b, c in tris])
        have.update(
            (min(lp[a], lp[b]), max(lp[a], lp[b])) for t in tris for a, b in ((t[0], t[1]), (t[1], t[2]), (t[0], t[2]))
        )
    if not new:
        return faces
    return _clean(np.concatenate([faces, np.asarray(new, dtype=np.int64)]))


HEM_STEP = 0.5
"""How far (texels) the decode carries a garment's own edge past its last masked texels. A texel
is in the mask when its ray meets the garment, so the true edge lies between the last texel in and
the first one out: on average half a texel beyond the grid, which the grid alone loses."""


def _hem_outward(faces, tex, gutter, mask, ras, step):
    """The boundary vertices of the texel grid that face unmasked texels of their own island (a
    garment edge: hem, cuff, neckline, an opening; seam edges, on gutter entries, are left out) and
    the grid step toward those neighbours. Returns None or (boundary edges, vertices (K,), their
    texel (row, col) (K, 2), step (K, 2), fraction of that step to go (K,))."""
    if len(faces) == 0 or step <= 0:
        return None
    be = boundary_edges(faces)
    be = be[~gutter[be[:, 0]] & ~gutter[be[:, 1]]]
    if len(be) == 0:
        return None
    r = ras.resolution
    verts = np.unique(be)
    row, col = tex[verts] // r, tex[verts] % r
    steps = np.asarray(_OFFSETS, dtype=np.float64)
    unit = steps / np.linalg.norm(steps, axis=1, keepdims=True)
    open_nb = []
    for di, dj in _OFFSETS:
        rr, cc = row + di, col + dj
        inb = (rr >= 0) & (rr < r) & (cc >= 0) & (cc < r)
        rr, cc = np.clip(rr, 0, r - 1), np.clip(cc, 0, r - 1)
        open_nb.append(inb & ras.valid[rr, cc] & ~mask[rr, cc] & (ras.island[rr, cc] == ras.island[row, col]))
    open_nb = np.stack(open_nb, 1)
    direction = open_nb.astype(np.float64) @ unit  # away from the mask, toward its open neighbours
    cosang = np.where(open_nb, direction @ unit.T, -np.inf)
    best = np.argmax(cosang, axis=1)
    good = open_nb.any(1) & (np.linalg.norm(direction, axis=1) > 1e-9)
    if not good.any():
        return None
    st = steps[best[good]].astype(np.int64)
    return be, verts[good], np.stack([row[good], col[good]], 1), st, step / np.linalg.norm(st, axis=1)


def _add_strip(faces, n, be, verts):
    """Two triangles per boundary edge to the new copies of its ends (entries ``n``, ``n + 1``, ...
    after the ``n`` there are; an end without a copy makes one of them degenerate, dropped)."""
    new_of = np.full(n, -1, dtype=np.int64)
    new_of[verts] = n + np.arange(len(verts))
    a, b = be[:, 0], be[:, 1]
    a2 = np.where(new_of[a] >= 0, new_of[a], a)
    b2 = np.where(new_of[b] >= 0, new_of[b], b)
    strip = np.concatenate([np.stack([b, a, a2], 1), np.stack([b, a2, b2], 1)])
    return _clean(np.concatenate([faces, strip]))


def _atlas_hem(faces, tex, gutter, mask, ras, layout, body_vertices, ref, uv, vm, step):
    """Body atlas: each hem vertex's body point lies ``step`` texels toward its open neighbour
    (projected onto the body), its value is its texel's. Returns (faces, None or the new entries'
    (face, bary, uv, value rows))."""
    out = _hem_outward(faces, tex, gutter, mask, ras, step)
    if out is None:
        return faces, None
    be, verts, rc, st, t = out
    o = rc + st
    fo, bo = ras.face[o[:, 0], o[:, 1]], ras.bary[o[:, 0], o[:, 1]]
    p_o, _ = layout.surface(body_vertices, fo, bo)
    cl = closest_points(body_vertices, layout.faces, ref[verts] + t[:, None] * (p_o - ref[verts]))
    uv_new = uv[verts] + t[:, None] * (layout.point_uv(fo, bo) - uv[verts])
    return _add_strip(faces, len(uv), be, verts), (cl.face, cl.bary, uv_new, vm[verts])


def _cylinder_hem(faces, tex, mask, ras, uv, vm, step):
    """Cylinder: a texel stores a 3D position, so each hem vertex carries it on along the grid,
    ``step`` texels past its texel on the line through the texel behind it (skipped where that one
    is not in the mask). Returns (faces, None or the new entries' (face -1, bary 0, uv, value
    rows))."""
    r = ras.resolution
    out = _hem_outward(faces, tex, np.zeros(len(uv), dtype=bool), mask, ras, step)
    if out is None:
        return faces, None
    be, verts, rc, st, t = out
    back = rc - st
    inb = ((back >= 0) & (back < r)).all(1)
    back = np.clip(back, 0, r - 1)
    keep = inb & mask[back[:, 0], back[:, 1]]
    if not keep.any():
        return faces, None
    verts, rc, st, t, back = verts[keep], rc[keep], st[keep], t[keep], back[keep]
    own, behind = rc[:, 0] * r + rc[:, 1], back[:, 0] * r + back[:, 1]
    k = np.arange(len(verts))
    rows = sp.csr_matrix(
        (np.concatenate([1.0 + t, -t]), (np.concatenate([k, k]), np.concatenate([own, behind]))), shape=(len(k), r * r)
    )
    uv_new = uv[verts] + t[:, None] * st[:, ::-1] * np.array([1.0, -1.0]) / r  # (row, col) -> (u, v)
    k = len(verts)
    return _add_strip(faces, len(uv), be, verts), (np.full(k, -1, np.int64), np.zeros((k, 3)), uv_new, rows)


def build_map_mesh(
    mask: np.ndarray,
    layout,
    resolution: int,
    body_vertices: np.ndarray | None = None,
    tpose_distance: np.ndarray | None = None,
    hem_step: float = HEM_STEP,
) -> MapMesh:
    """Triangulate ``mask`` on ``layout`` at ``resolution`` (stitched across atlas seams).

    ``body_vertices`` are the T-posed body the geometric choices (diagonals, seam matching,
    orientation) are made on; the body atlas needs them, the cylinder does not. ``tpose_distance``
    (R, R) or (R, R, 1), the garment's own T-pose distance map (body atlas), puts each grid quad's
    diagonal on the shorter one of the decoded T-pose garment (body point + distance * normal; loose
    cloth and distance steps between neighbours otherwise get long bridging triangles) and makes the
    seam-hole fill measure its new edges there too, and drops grid blocks with a seam entry that span
    more than 3.5 texels on it; without it only the body counts. ``hem_step`` (texels; 0: none) is
    how far the hem strip carries the garment's own edges past the last masked texels."""
    r = int(resolution)
    ras = layout.rasterize(r)
    m = np.asarray(mask, dtype=bool)
    if m.shape != (r, r):
        raise InputError(f"A mask of shape {m.shape} does not match the resolution {r}.")
    tex, isl, face, bary, vm, gutter = _entries(m, ras, layout)
    if len(tex) == 0:
        raise InputError("The garment mask is empty: there is no garment to reconstruct.")
    atlas = isinstance(layout, BodyAtlasLayout)
    if atlas:
        if body_vertices is None:
            raise ConfigError("Triangulating a body-atlas mask needs the T-posed body vertices.")
        ref, frames = layout.surface(np.asarray(body_vertices, dtype=np.float64), face, bary)
        nrm = frames[..., 2]
        uv = layout.point_uv(face, bary)
        dec = ref
        if tpose_distance is not None:
            td = np.asarray(tpose_distance, dtype=np.float64)
            if td.shape[:2] != (r, r) or td.size != r * r:
                raise InputError(f"A T-pose distance map must be (R, R) or (R, R, 1) with R = {r}, got {td.shape}.")
            dec = ref + (vm @ td.reshape(-1))[:, None] * nrm
    else:
        uv = texel_uv(r).reshape(-1, 2)[tex]
        ref = np.concatenate([uv, np.zeros((len(uv), 1))], axis=1)
        nrm = None
    faces = _grid_triangles(tex, isl, dec if atlas else ref, r)
    n_grid = len(tex)
    ext = None
    rep = np.arange(len(tex))
    if atlas and len(faces):
        el = _side_lengths(ref, faces)
        h = float(np.median(el[:, :2]))
        faces = faces[el.max(1) <= 3.5 * h]
        if tpose_distance is not None and len(faces):
            # a block with seam entries where the island border turns: on the body it is short, on
            # cloth standing off the body (a trouser hem round the ankle) it can span the opening
            faces = faces[~(gutter[faces].any(1) & (_side_lengths(dec, faces).max(1) > 3.5 * h))]
        faces = _orient_islands(faces, isl, ref, nrm)
        faces, rep = _stitch(faces, ref, gutter, h)
        hl = np.maximum(texel_spacing_at(layout, body_vertices, r, uv), h)
        faces = _close(faces, rep, ref, dec, uv * r, gutter, isl, h, hl, r)
        faces, ext = _atlas_hem(
            faces, tex, gutter, m, ras, layout, np.asarray(body_vertices, np.float64), ref, uv, vm, hem_step
        )
    elif not atlas:
        faces, ext = _cylinder_hem(faces, tex, m, ras, uv, vm, hem_step)
    if ext is not None:  # the hem strip's entries, each its own vertex
        k = len(ext[2])
        face, bary, uv = np.concatenate([face, ext[0]]), np.concatenate([bary, ext[1]]), np.concatenate([uv, ext[2]])
        vm = sp.vstack([vm, ext[3]]).tocsr()
        gutter = np.concatenate([gutter, np.zeros(k, dtype=bool)])
        rep = np.concatenate([rep, len(tex) + np.arange(k)])
        tex = np.concatenate([tex, np.full(k, -1, dtype=np.int64)])
    hem = np.arange(len(tex)) >= n_grid  # the hem strip's entries
    used = np.unique(faces) if len(faces) else np.unique(rep)
    new_id = np.full(len(tex), -1, dtype=np.int64)
    new_id[used] = np.arange(len(used))
    # members of an output vertex: every entry whose representative is it
    owner = new_id[rep]
    ok = owner >= 0
    cnt = np.bincount(owner[ok], minlength=len(used)).astype(np.float64)
    avg = sp.csr_matrix((1.0 / cnt[owner[ok]], (owner[ok], np.nonzero(ok)[0])), shape=(len(used), len(tex)))
    seam_v = np.zeros(len(used), dtype=bool)
    seam_v[owner[ok & gutter]] = True
    hem_v = np.zeros(len(used), dtype=bool)
    hem_v[owner[ok & hem]] = True
    out_faces = new_id[faces] if len(faces) else np.zeros((0, 3), dtype=np.int64)
    out_faces, src = _split_pinches(out_faces, len(used))
    return MapMesh(
        faces=out_faces,
        uv=uv[used][src],
        value_matrix=vm,
        average=avg[src],
        entry_face=face,
        entry_bary=bary,
        layout=layout.name,
        resolution=r,
        seam_vertex=seam_v[src],
        hem_vertex=hem_v[src],
    )


_MESH_CACHE: OrderedDict[tuple, MapMesh] = OrderedDict()


def clear_mesh_cache() -> None:
    """Forget the cached triangulations (benchmarks time a cold conversion)."""
    _MESH_CACHE.clear()


def map_mesh(
    maps: GarmentMaps, body, mask: np.ndarray | None = None, body_vertices: np.ndarray | None = None
) -> MapMesh:
    """The (cached) triangulation of ``mask`` (default: the maps' own) for these maps' layout; on
    the body atlas it also depends on the maps' T-pose distances (:func:`build_map_mesh`)."""
    m = maps.mask if mask is None else np.asarray(mask, dtype=bool)
    lo = maps_layout(maps, body)
    bv = td = None
    if maps.layout == "body_atlas":
        bv = body.tpose_vertices(maps.shape) if body_vertices is None else body_vertices
        td = np.ascontiguousarray(maps.tpose[..., 0], dtype=np.float64)
    key = (
        id(body),
        maps.layout,
        maps.resolution,
        maps.y0,
        maps.drop_max,
        maps.normal_smoothing,
        np.packbits(m).tobytes(),
        None if bv is None else hash(np.asarray(bv, dtype=np.float64).tobytes()),
        None if td is None else hash(td.tobytes()),
    )
    if key not in _MESH_CACHE:
        _MESH_CACHE[key] = build_map_mesh(m, lo, maps.resolution, bv, td)
        while len(_MESH_CACHE) > 8:
            _MESH_CACHE.popitem(last=False)
    _MESH_CACHE.move_to_end(key)
    return _MESH_CACHE[key]


def maps_to_mesh(
    maps: GarmentMaps,
    body,
    shape: np.ndarray | None = None,
    pose: np.ndarray | None = None,
    translation: np.ndarray | None = None,
    *,
    shift: np.ndarray | None = None,
    field: np.ndarray | None = None,
    smooth: int = 0,
    body_vertices: np.ndarray | None = None,
):
    """Garment mesh (trimesh, with UVs) of ``maps``: the T-pose one, or with ``shift`` (R, R, 3) the
    posed one for ``pose``/``translation`` (``body.forward``). ``field`` replaces the mask by
    ``field > 0`` (e.g. a predicted bi-distance field); ``smooth`` Taubin iterations;
    ``body_vertices`` (the posed or T-posed body) skips the body model's forward pass."""
    import trimesh

    faces, verts, uv = maps_to_arrays(
        maps, body, shape, pose, translation, shift=shift, field=field, smooth=smooth, body_vertices=body_vertices
    )
    mesh = trimesh.Trimesh(verts, faces, process=False)
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv)
    mm = map_mesh(maps, body, _decode_mask(maps, body, field), _tpose_body(maps, body, shape, shift, body_vertices))
    mesh.vertex_attributes["seam"] = mm.seam_vertex.astype(np.float64)
    mesh.vertex_attributes["hem"] = mm.hem_vertex.astype(np.float64)
    return mesh


def _decode_mask(maps, body, field):
    if field is None:
        return maps.mask
    valid = maps_layout(maps, body).rasterize(maps.resolution).valid
    return mask_from_field(field) & valid


def _tpose_body(maps, body, shape, shift, body_vertices):
    if maps.layout != "body_atlas":
        return None
    shp = maps.shape if shape is None else np.asarray(shape, dtype=np.float64)
    if body_vertices is None or shift is not None:
        return body.tpose_vertices(shp)
    return body_vertices


def maps_to_arrays(
    maps, body, shape=None, pose=None, translation=None, *, shift=None, field=None, smooth=0, body_vertices=None
):
    """Like :func:`maps_to_mesh` but returns (faces, vertices, uv) arrays; ``shift`` (T, R, R, 3) with
    ``pose`` (T, J, 3) gives vertices (T, N, 3) over one fixed triangulation (an animation)."""
    shp = maps.shape if shape is None else np.asarray(shape, dtype=np.float64)
    lo = maps_layout(maps, body)
    tbv = _tpose_body(maps, body, shape, shift, body_vertices)
    mm = map_mesh(maps, body, _decode_mask(maps, body, field), tbv)
    if shift is None:
        if pose is not None:
            raise ConfigError("Decoding a posed garment needs its shift map.")
        if maps.layout == "cylinder":
            root = root_joint(body, shp)
            verts = mm.positions(maps.tpose, lo, mode="tpose", root=root)
        else:
            verts = mm.positions(maps.tpose, lo, tbv, mode="tpose")
    else:
        s = np.asarray(shift, dtype=np.float64)
        if s.shape[-3:] != (maps.resolution, maps.resolution, 3):
            raise InputError(f"A shift map must be (R, R, 3) with R = {maps.resolution}, got {s.shape}.")
        if body_vertices is not None and maps.layout == "body_atlas":
            pv, root = np.asarray(body_vertices, dtype=np.float64), None
        else:
            out = body.forward(pose, shp, translation)
            pv, root = out.vertices, np.asarray(out.joints)[..., 0, :]
        if maps.layout == "cylinder":
            if root is None:
                root = np.zeros(3)
            verts = mm.positions(s, lo, mode="shift", root=root)
        else:
            verts = mm.positions(s, lo, pv, mode="shift")
    verts = taubin_smooth(mm.faces, verts, smooth)
    return mm.faces, verts, mm.uv
