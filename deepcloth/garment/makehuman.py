"""Real garments: MakeHuman clothes (``.obj`` + ``.mhclo``) on any Anny body shape and pose.

A ``.mhclo`` binds every garment vertex to three vertices of the hm08 base mesh (mostly its helper
"tights" vertices) with weights and an offset scaled per axis by the ``x/y/z_scale`` reference
distances. Evaluated on ``base_hm08.obj`` it puts the garment on MakeHuman's default body, which is
exactly Anny's template (``anny = 0.1 * (x, -z, y)`` of hm08, vertex ``i`` of Anny being hm08 vertex
``base_mesh_vertex_indices[i]``), in MakeHuman's A-pose.

To follow any Anny shape and pose, :func:`bind_to_surface` re-binds each garment vertex to Anny's own
surface: the closest point (body triangle + barycentrics) and the offset expressed in the local
frame there (smooth normal, tangent along the triangle's first edge). :func:`SurfaceBinding.apply`
evaluates it on any vertices of the same body topology (rest, T-posed, posed, reshaped): on the
default A-pose body it reproduces the MakeHuman placement exactly.

Shipped garments (``deepcloth/data/makehuman/``, CC0): the original ``.obj`` and ``.mhclo`` files
and the helper-vertex subset of ``base_hm08.obj`` their bindings use.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deepcloth.errors import InputError, MissingInputError
from deepcloth.geometry import closest_points, components, edge_lengths, edges, signed_distance, vertex_normals

DATA_DIR = Path(__file__).resolve().parents[1] / "data" / "makehuman"
"""Garments committed with the package (CC0, see LICENSE.ASSETS_CC0.md there)."""

HM08_VERTEX_COUNT = 19158


def hm08_to_anny(points: np.ndarray) -> np.ndarray:
    """hm08 coordinates (decimetres, Y up) -> Anny's frame (metres, Z up, facing -Y)."""
    p = np.asarray(points, dtype=np.float64)
    return 0.1 * np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)


# --------------------------------------------------------------------------------------------
# File parsing (validated, no native parser sees these files first)
# --------------------------------------------------------------------------------------------


@dataclass
class ObjMesh:
    """An OBJ read in file order (vertex ``i`` is the ``i``-th ``v`` line)."""

    vertices: np.ndarray
    """(N, 3) float64."""
    faces: np.ndarray
    """(F, 3) int64 triangles (polygons fanned)."""
    face_uvs: np.ndarray | None
    """(F, 3, 2) per-corner UVs, or None when the file has none."""
    groups: np.ndarray
    """(F,) index of the ``g``/``o`` group of each triangle."""


def read_obj(path: str | Path) -> ObjMesh:
    """Read a Wavefront OBJ keeping the vertex order (MakeHuman bindings refer to it)."""
    p = Path(path)
    if not p.is_file():
        raise MissingInputError(f"OBJ file {p} does not exist.")
    verts, uvs, faces, fuv, groups = [], [], [], [], []
    group = 0
    try:
        text = p.read_text(encoding="utf-8", errors="replace")
    except OSError as err:
        raise InputError(f"Cannot read OBJ file {p}: {err.strerror or err}.") from err
    try:
        for line in text.splitlines():
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("vt "):
                uvs.append([float(x) for x in line.split()[1:3]])
            elif line.startswith(("g ", "o ")):
                group += 1
            elif line.startswith("f "):
                corners = [c.split("/") for c in line.split()[1:]]
                vi = [int(c[0]) for c in corners]
                ti = [int(c[1]) if len(c) > 1 and c[1] else 0 for c in corners]
                for k in range(1, len(vi) - 1):
                    faces.append([vi[0], vi[k], vi[k + 1]])
                    fuv.append([ti[0], ti[k], ti[k + 1]])
                    groups.append(group)
    except (ValueError, IndexError) as err:
        raise InputError(f"OBJ file {p} has a malformed line ({err}).") from err
    v = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(v) == 0 or len(f) == 0:
        raise InputError(f"OBJ file {p} has no vertices or no faces.")
    f = np.where(f < 0, f + len(v) + 1, f) - 1
    if f.min() < 0 or f.max() >= len(v) or not np.isfinite(v).all():
        raise InputError(f"OBJ file {p} has out-of-range face indices or non-finite coordinates.")
    t = np.asarray(fuv, dtype=np.int64)
    face_uvs = None
    if uvs and (t > 0).all():
        uv = np.asarray(uvs, dtype=np.float64)
        t = t - 1
        if t.max() < len(uv):
            face_uvs = uv[t]
    return ObjMesh(v, f, face_uvs, np.asarray(groups, dtype=np.int64))


@dataclass
class Mhclo:
    """A parsed MakeHuman ``.mhclo`` binding."""

    name: str
    obj_file: str
    ref: np.ndarray
    """(N, 3) int64 hm08 vertex indices per garment vertex."""
    weights: np.ndarray
    """(N, 3) float64 weights."""
    offsets: np.ndarray
    """(N, 3) float64 offsets (hm08 axes, before scaling)."""
    scales: dict
    """axis ('x', 'y', 'z') -> (vertex a, vertex b, reference distance)."""
    delete_verts: np.ndarray
    """(K,) hm08 body vertices the garment hides."""


def parse_mhclo(path: str | Path) -> Mhclo:
    """Parse a ``.mhclo`` file (single-vertex lines become weight-1 bindings)."""
    p = Path(path)
    if not p.is_file():
        raise MissingInputError(f"MakeHuman clothes file {p} does not exist.")
    name, obj_file, scales = p.stem, p.stem + ".obj", {}
    ref, w, off, dele = [], [], [], []
    mode = None
    try:
        for raw in p.read_text(encoding="utf-8", errors="replace").splitlines():
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            tok = line.split()
            head = tok[0]
            if head[0].isdigit() or head[0] == "-":
                if mode == "verts":
                    if len(tok) >= 9:
                        ref.append([int(x) for x in tok[:3]])
                        w.append([float(x) for x in tok[3:6]])
                        off.append([float(x) for x in tok[6:9]])
                    elif len(tok) == 1:
                        ref.append([int(tok[0])] * 3)
                        w.append([1.0, 0.0, 0.0])
                        off.append([0.0, 0.0, 0.0])
                    else:
                        raise ValueError(f"binding line with {len(tok)} values")
                elif mode == "delete_verts":
                    k = 0
                    while k < len(tok):
                        if k + 2 < len(tok) and tok[k + 1] == "-":
                            dele.extend(range(int(tok[k]), int(tok[k + 2]) + 1))
                            k += 3
                        else:
                            dele.append(int(tok[k]))
                            k += 1
                continue
            mode = None
            if head == "name" and len(tok) > 1:
                name = tok[1]
            elif head == "obj_file" and len(tok) > 1:
                obj_file = tok[1]
            elif head in ("x_scale", "y_scale", "z_scale") and len(tok) >= 4:
                scales[head[0]] = (int(tok[1]), int(tok[2]), float(tok[3]))
            elif head == "verts":
                mode = "verts"
            elif head == "delete_verts":
                mode = "delete_verts"
    except ValueError as err:
        raise InputError(f"MakeHuman clothes file {p} has a malformed line ({err}).") from err
    if not ref:
        raise InputError(f"MakeHuman clothes file {p} binds no vertex.")
    if re.search(r"[/\\]", obj_file) or obj_file.startswith("."):
        raise InputError(f"MakeHuman clothes file {p} names an OBJ outside its folder.")
    return Mhclo(
        name,
        obj_file,
        np.asarray(ref, dtype=np.int64),
        np.asarray(w),
        np.asarray(off),
        scales,
        np.asarray(dele, dtype=np.int64),
    )


def evaluate_mhclo(clo: Mhclo, base_vertices: np.ndarray) -> np.ndarray:
    """Garment vertices (hm08 coordinates) of a binding on hm08 vertices ``base_vertices``
    (``(19158, 3)``, or a mapping-like array indexed by hm08 vertex id)."""
    b = np.asarray(base_vertices, dtype=np.float64)
    if clo.ref.max() >= len(b) or clo.ref.min() < 0:
        raise InputError(f"The binding of {clo.name} refers to hm08 vertices the base mesh does not have.")
    s = np.ones(3)
    for k, axis in enumerate("xyz"):
        if axis in clo.scales:
            a, c, ref = clo.scales[axis]
            if ref > 0:
                s[k] = abs(b[a, k] - b[c, k]) / ref
    return np.einsum("nk,nkc->nc", clo.weights, b[clo.ref]) + clo.offsets * s


# --------------------------------------------------------------------------------------------
# Base mesh
# --------------------------------------------------------------------------------------------


def load_hm08_vertices(path: str | Path | None = None) -> np.ndarray:
    """(19158, 3) hm08 vertices (decimetres, Y up): from a full ``base_hm08.obj`` or from the shipped
    ``hm08_used_vertices.npz`` (only the vertices the shipped bindings and Anny use; others NaN)."""
    if path is None:
        path = DATA_DIR / "hm08_used_vertices.npz"
    p = Path(path)
    if p.suffix == ".npz":
        if not p.is_file():
            raise MissingInputError(f"hm08 vertex file {p} does not exist.")
        with np.load(p, allow_pickle=False) as z:
            idx, pos = z["index"].astype(np.int64), z["position"].astype(np.float64)
        out = np.full((HM08_VERTEX_COUNT, 3), np.nan)
        out[idx] = pos
        return out
    v = read_obj(p).vertices
    if len(v) != HM08_VERTEX_COUNT:
        raise InputError(f"{p} has {len(v)} vertices; the hm08 base mesh has {HM08_VERTEX_COUNT}.")
    return v


def anny_default_vertices(body, hm08: np.ndarray | None = None) -> np.ndarray:
    """(V, 3) Anny's template (MakeHuman's default body, A-pose) in Anny's frame, from hm08."""
    idx = getattr(body, "base_mesh_vertex_indices", None)
    if idx is None:
        raise InputError("MakeHuman garments need a body model built on hm08 (Anny).")
    h = load_hm08_vertices() if hm08 is None else hm08
    v = hm08_to_anny(h[np.asarray(idx, dtype=np.int64)])
    if not np.isfinite(v).all():
        raise InputError("The hm08 vertex table lacks vertices of the body model.")
    return v


# --------------------------------------------------------------------------------------------
# Binding to Anny's surface
# --------------------------------------------------------------------------------------------


def _frames(vertices, faces, face_idx, bary):
    v = np.asarray(vertices, dtype=np.float64)
    corners = faces[face_idx]
    pts = np.einsum("...nkc,nk->...nc", v[..., corners, :], bary)
    vn = vertex_normals(v, faces)
    n = np.einsum("...nkc,nk->...nc", vn[..., corners, :], bary)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    e = v[..., corners[:, 1], :] - v[..., corners[:, 0], :]
    t = e - np.sum(e * n, -1, keepdims=True) * n
    t /= np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)
    b = np.cross(n, t)
    return pts, np.stack([t, b, n], axis=-1)


@dataclass
class SurfaceBinding:
    """Garment vertices bound to a body surface at K places each: triangle, barycentrics, offset in
    the local frame there, and a weight. Place 0 is the closest point; the others (the nearest body
    vertices around it) blend their predictions of the tangential placement, which smooths the
    garment where the body folds (armpits, crotch) instead of tearing it between two body parts;
    the height over the body along the normal comes from the closest point alone."""

    face: np.ndarray
    """(N, K) body triangles."""
    bary: np.ndarray
    """(N, K, 3) barycentrics."""
    local: np.ndarray
    """(N, K, 3) offset in the (tangent, bitangent, normal) frame at that place."""
    weight: np.ndarray
    """(N, K) blending weights, rows sum to 1."""
    body_faces: np.ndarray
    """(F, 3) body triangles the binding refers to."""

    def apply(self, body_vertices: np.ndarray) -> np.ndarray:
        """Garment vertices (N, 3) or (T, N, 3) on body vertices (V, 3) or (T, V, 3)."""
        n, k = self.face.shape
        pts, fr = _frames(body_vertices, self.body_faces, self.face.reshape(-1), self.bary.reshape(-1, 3))
        pred = pts + np.einsum("...nij,nj->...ni", fr, self.local.reshape(-1, 3))
        pred = pred.reshape(pred.shape[:-2] + (n, k, 3))
        blend = np.einsum("...nkc,nk->...nc", pred, self.weight)
        # height over the body from the closest point (place 0), tangential placement blended:
        # the blend smooths folds without pulling the garment into concave parts of the body
        nrm = fr.reshape(fr.shape[:-3] + (n, k, 3, 3))[..., 0, :, 2]
        return blend + np.sum((pred[..., 0, :] - blend) * nrm, -1, keepdims=True) * nrm


def bind_to_surface(
    points: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray, neighbours: int = 24, radius: float = 0.05
) -> SurfaceBinding:
    """Bind points to the body surface: the closest point (weight 1) plus the ``neighbours`` - 1
    nearest body vertices, weighted by a Gaussian of their distance to the closest point
    (``radius`` m). Exact on the body it was made on, for any K."""
    from scipy.spatial import cKDTree

    f = np.asarray(body_faces, dtype=np.int64)
    bv = np.asarray(body_vertices, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    cl = closest_points(bv, f, p)
    cp, tri, bc = cl.point, cl.face, cl.bary
    faces_k = [tri[:, None].astype(np.int64)]
    bary_k = [bc[:, None]]
    w_k = [np.ones((len(p), 1))]
    k = int(neighbours) - 1
    if k > 0:
        # one incident triangle per body vertex, the vertex as its corner
        used = np.zeros(len(bv), dtype=bool)
        inc_face = np.zeros(len(bv), dtype=np.int64)
        inc_corner = np.zeros(len(bv), dtype=np.int64)
        for c in range(3):
            new = ~used[f[:, c]]
            idx = np.nonzero(new)[0]
            inc_face[f[idx, c]] = idx
            inc_corner[f[idx, c]] = c
            used[f[idx, c]] = True
        d, nn = cKDTree(bv[used]).query(cp, k=k)
        ids = np.nonzero(used)[0][nn]
        fk = inc_face[ids]
        b = np.zeros(fk.shape + (3,))
        np.put_along_axis(b, inc_corner[ids][..., None], 1.0, axis=-1)
        faces_k.append(fk)
        bary_k.append(b)
        w_k.append(np.exp(-0.5 * (d / radius) ** 2))
    face = np.concatenate(faces_k, 1)
    bary = np.concatenate(bary_k, 1)
    w = np.concatenate(w_k, 1)
    w /= w.sum(1, keepdims=True)
    pts, fr = _frames(bv, f, face.reshape(-1), bary.reshape(-1, 3))
    rep = np.repeat(p, face.shape[1], axis=0)
    local = np.einsum("nij,ni->nj", fr, rep - pts).reshape(face.shape + (3,))
    return SurfaceBinding(face, bary, local, w, f)


# --------------------------------------------------------------------------------------------
# Garments
# --------------------------------------------------------------------------------------------

OUTFITS = ("male_casualsuit01", "male_casualsuit02", "male_casualsuit03", "female_casualsuit01", "female_sportsuit01")


@dataclass
class MakeHumanGarment:
    """One garment piece of a MakeHuman outfit, bound to a body model's surface."""

    name: str
    """'<outfit>/<piece>', piece one of 'upper', 'pants', 'shorts', 'jumpsuit'."""
    kind: str
    """Garment type name (see ``GarmentType``)."""
    faces: np.ndarray
    """(F, 3) garment triangles."""
    rest_vertices: np.ndarray
    """(N, 3) the garment on MakeHuman's default body, A-pose, Anny's frame (m)."""
    binding: SurfaceBinding
    face_uvs: np.ndarray | None = None

    def on_body(self, body_vertices: np.ndarray):
        """The garment (trimesh) dressed on body vertices (rest, T-posed or posed, any shape)."""
        import trimesh

        return trimesh.Trimesh(self.binding.apply(body_vertices), self.faces, process=False)


def outfit_dir(outfit: str, root: str | Path | None = None) -> Path:
    """Folder of an outfit: ``root/<outfit>`` or the shipped copy."""
    base = DATA_DIR / "clothes" if root is None else Path(root)
    d = base / outfit
    if not d.is_dir():
        raise MissingInputError(f"MakeHuman outfit {outfit!r} not found under {base}.")
    return d


def load_outfit_rest(
    outfit: str, body, root: str | Path | None = None, hm08: np.ndarray | None = None
) -> tuple[ObjMesh, np.ndarray]:
    """The outfit OBJ and its vertices on the default body (Anny frame, A-pose)."""
    d = outfit_dir(outfit, root)
    clo = parse_mhclo(d / f"{outfit}.mhclo")
    obj = read_obj(d / clo.obj_file)
    if len(obj.vertices) != len(clo.ref):
        raise InputError(f"{outfit}: the OBJ has {len(obj.vertices)} vertices but the binding {len(clo.ref)}.")
    h = load_hm08_vertices() if hm08 is None else hm08
    rest = hm08_to_anny(evaluate_mhclo(clo, h))
    if not np.isfinite(rest).all():
        raise InputError(f"{outfit}: its binding needs hm08 vertices the vertex table lacks.")
    return obj, rest


def split_pieces(vertices: np.ndarray, faces: np.ndarray, root_z: float) -> list[tuple[str, np.ndarray]]:
    """Split an outfit into garment pieces by connected components: each component goes to 'upper'
    when most of it is above the root joint, else to the lower piece ('pants', or 'shorts' when it
    ends above the knees); an outfit with a component running from the chest to below the knees
    (a shirt sewn to its trousers) is one 'jumpsuit'. Returns (piece, face indices)."""
    _, lab = components(len(vertices), faces)
    face_lab = lab[np.asarray(faces)[:, 0]]
    upper, lower, whole = [], [], []
    for k in np.unique(face_lab):
        c = np.flatnonzero(face_lab == k)
        z = vertices[np.unique(faces[c])][:, 2]
        if z.max() > root_z + 0.3 and z.min() < root_z - 0.4:
            whole.append(c)  # one piece from the chest to below the knees
        else:
            (upper if np.median(z) > root_z else lower).append(c)
    out = []
    if whole:
        out.append(("jumpsuit", np.sort(np.concatenate(whole + upper + lower))))
        return out
    if upper:
        out.append(("upper", np.sort(np.concatenate(upper))))
    if lower:
        fl = np.sort(np.concatenate(lower))
        zmin = vertices[np.unique(faces[fl])][:, 2].min()
        out.append(("pants" if zmin < root_z - 0.55 else "shorts", fl))
    return out


def load_garments(
    body, outfits=OUTFITS, root: str | Path | None = None, hm08: np.ndarray | None = None
) -> list[MakeHumanGarment]:
    """All garment pieces of MakeHuman outfits, bound to ``body``'s surface (Anny)."""
    base = anny_default_vertices(body, hm08)
    faces = np.asarray(body.faces, dtype=np.int64)
    try:
        rest_root_z = float(np.asarray(body.rest_joints())[0, 2]) if hasattr(body, "rest_joints") else None
    except (TypeError, ValueError):
        rest_root_z = None
    if rest_root_z is None:
        # the pelvis: the top of the legs, about 52 % of the standing height above the soles
        rest_root_z = float(base[:, 2].min() + 0.52 * np.ptp(base[:, 2]))
    out = []
    for outfit in outfits:
        obj, rest = load_outfit_rest(outfit, body, root, hm08)
        for piece, fidx in split_pieces(rest, obj.faces, rest_root_z):
            used = np.unique(obj.faces[fidx])
            remap = np.full(len(rest), -1, dtype=np.int64)
            remap[used] = np.arange(len(used))
            pf = remap[obj.faces[fidx]]
            pv = rest[used]
            binding = bind_to_surface(pv, base, faces)
            fuv = obj.face_uvs[fidx] if obj.face_uvs is not None else None
            out.append(MakeHumanGarment(f"{outfit}/{piece}", piece, pf, pv, binding, fuv))
    return out


def follow_quality(
    garment: MakeHumanGarment, body_vertices: np.ndarray, body_faces: np.ndarray, rest_body_vertices: np.ndarray
) -> dict[str, float]:
    """How well a bound garment follows a body (``body_vertices``, e.g. posed) from a reference
    state of the same body (``rest_body_vertices``, e.g. its rest pose): penetration (share of
    garment vertices inside the body and their mean depth, mm) and stretch (|edge length ratio - 1|
    of the garment between the two states: p99 and max) beside that of the body surface under the
    garment (``body_stretch_p99`` / ``_max``: the skinning's own stretch the garment inherits)."""
    gv = garment.binding.apply(body_vertices)
    g0 = garment.binding.apply(rest_body_vertices)
    sd = -signed_distance(body_vertices, body_faces, gv)  # > 0 inside
    inside = sd > 1e-4
    e = edges(garment.faces)
    l0, l1 = edge_lengths(g0, e), edge_lengths(gv, e)
    ok = l0 > 1e-6
    st = np.abs(l1[ok] / l0[ok] - 1.0)
    under = np.asarray(body_faces)[np.unique(garment.binding.face[:, 0])]  # body faces under the garment
    be = edges(under)
    b0, b1 = edge_lengths(rest_body_vertices, be), edge_lengths(body_vertices, be)
    bok = b0 > 1e-6
    return {
        "penetrating_fraction": float(inside.mean()),
        "penetration_mean_mm": float(1000 * sd[inside].mean()) if inside.any() else 0.0,
        "stretch_p99": float(np.percentile(st, 99)),
        "stretch_max": float(st.max()),
        "body_stretch_p99": float(np.percentile(np.abs(b1[bok] / b0[bok] - 1.0), 99)),
        "body_stretch_max": float(np.abs(b1[bok] / b0[bok] - 1.0).max()),
    }


def write_hm08_subset(base_obj: str | Path, clothes_root: str | Path, body, out: str | Path, outfits=OUTFITS) -> int:
    """Write the hm08 vertices that Anny and the bindings of ``outfits`` use (``index``,
    ``position``) to an .npz: how ``deepcloth/data/makehuman/hm08_used_vertices.npz`` was made from
    MakeHuman's ``base_hm08.obj``. Returns the number of vertices written."""
    h = load_hm08_vertices(base_obj)
    used = [np.asarray(body.base_mesh_vertex_indices, dtype=np.int64)]
    for o in outfits:
        clo = parse_mhclo(outfit_dir(o, clothes_root) / f"{o}.mhclo")
        used.append(clo.ref.ravel())
        used.extend(np.array(v[:2], dtype=np.int64) for v in clo.scales.values())
    idx = np.unique(np.concatenate(used))
    np.savez_compressed(Path(out), index=idx.astype(np.int32), position=h[idx])
    return int(len(idx))
