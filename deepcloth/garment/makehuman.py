"""Real garments: MakeHuman clothes (``.obj`` + ``.mhclo``) on any Anny body shape and pose.

A ``.mhclo`` binds every garment vertex to three vertices of the hm08 base mesh (mostly its helper
"tights" vertices) with weights and an offset scaled per axis by the ``x/y/z_scale`` reference
distances. Evaluated on ``base_hm08.obj`` it puts the garment on MakeHuman's default body, which is
exactly Anny's template (``anny = 0.1 * (x, -z, y)`` of hm08, vertex ``i`` of Anny being hm08 vertex
``base_mesh_vertex_indices[i]``), in MakeHuman's A-pose. :func:`parse_mhclo` reads the files as
MakeHuman's own proxy reader does (keywords anywhere, data lines by the current section).

Outfits come from the bundled folder or any folder (:func:`find_outfit`): ``DIR/NAME/NAME.mhclo``
or a folder that directly holds one outfit's files. :func:`split_pieces` cuts an outfit into
garment pieces (upper, pants, shorts, skirt, dress, jumpsuit; footwear is recognised and left out)
and :func:`inner_layer_faces` finds the layers of a piece hidden under another layer of it (a
collar folded over, a jacket over a shirt), which :func:`load_garments` drops by default so the
encoded garment is the outer surface a scan sees.

To follow any Anny shape and pose, :func:`bind_to_surface` re-binds each garment vertex to Anny's own
surface: the closest point (body triangle + barycentrics) and the offset expressed in the local
frame there (smooth normal, tangent along the triangle's first edge). :func:`SurfaceBinding.apply`
evaluates it on any vertices of the same body topology (rest, T-posed, posed, reshaped): on the
default A-pose body it reproduces the MakeHuman placement exactly.

Shipped garments (``deepcloth/data/makehuman/``, CC0): the original ``.obj`` and ``.mhclo`` files
of five outfits and all 19,158 vertices of ``base_hm08.obj`` (``hm08_vertices.npz``), so any
binding to hm08 evaluates.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deepcloth.errors import InputError, MissingInputError
from deepcloth.geometry import (
    MeshScene,
    closest_points,
    components,
    edge_lengths,
    edges,
    face_normals,
    remove_unused,
    signed_distance,
    vertex_normals,
)

DATA_DIR = Path(__file__).resolve().parents[1] / "data" / "makehuman"
"""Garments committed with the package (CC0, see LICENSE.ASSETS_CC0.md there)."""

HM08_FILE = DATA_DIR / "hm08_vertices.npz"
"""All vertices of MakeHuman's ``base_hm08.obj`` (``position``, decimetres, Y up)."""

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
    shears: dict | None = None
    """'' / 'l_' / 'r_' -> axis -> (vertex a, vertex b, reference low, reference high): the older
    ``shear_x`` / ``l_shear_x`` / ``r_shear_x`` lines, used when there is no ``x/y/z_scale``."""
    material: str | None = None
    """The ``material`` file named (``.mhmat``, next to the ``.mhclo``), if any; not read."""
    version: int = 110


# The keywords of MakeHuman's proxy reader (apps/proxy.py, loadTextProxy). Any of them may appear
# anywhere, also inside the ``verts`` block; a line that is not a keyword is data of the current
# section (verts, weights, delete_verts).
_MHCLO_KEYWORDS = frozenset(
    "name uuid description author license homepage tag version z_depth max_pole special_pose verts "
    "weights delete_verts obj_file material vertexboneweights_file backface_culling transparent "
    "uvLayer x_scale y_scale z_scale shear_x shear_y shear_z l_shear_x l_shear_y l_shear_z r_shear_x "
    "r_shear_y r_shear_z basemesh shapekey subsurf shrinkwrap solidify objfile_layer uvtex_layer "
    "use_projection mask_uv_layer texture_uv_layer delete vertexgroup_file".split()
)


def parse_mhclo(path: str | Path) -> Mhclo:
    """Parse a ``.mhclo`` file the way MakeHuman's proxy reader does: keyword lines (``name``,
    ``obj_file``, ``material``, ``x/y/z_scale``, ...) are read wherever they appear, also after
    ``verts 0``; other lines are data of the current section — a binding (one hm08 vertex, or
    three vertices, three weights and optionally three offsets), a ``weights`` pair, or
    ``delete_verts`` indices and ``a - b`` ranges. Raises InputError for a malformed line, a file
    that binds no vertex, MakeHuman's version-120 fitting (four reference vertices, not supported)
    or an OBJ named outside the file's folder."""
    p = Path(path)
    if not p.is_file():
        raise MissingInputError(f"MakeHuman clothes file {p} does not exist.")
    name, obj_file, material, version = p.stem, p.stem + ".obj", None, 110
    scales: dict = {}
    shears: dict = {}
    ref, w, off, dele = [], [], [], []
    mode = None
    try:
        text = p.read_text(encoding="utf-8", errors="replace")
    except OSError as err:
        raise InputError(f"Cannot read MakeHuman clothes file {p}: {err.strerror or err}.") from err
    for number, raw in enumerate(text.splitlines(), 1):
        tok = raw.split("#", 1)[0].split()
        if not tok:
            continue
        head = tok[0]
        try:
            if head in _MHCLO_KEYWORDS:
                if head in ("verts", "weights", "delete_verts"):
                    mode = head
                elif head == "name" and len(tok) > 1:
                    name = " ".join(tok[1:])
                elif head == "obj_file" and len(tok) > 1:
                    obj_file = tok[1]
                elif head == "material" and len(tok) > 1:
                    material = tok[1]
                elif head == "version" and len(tok) > 1:
                    version = int(tok[1])
                elif head in ("x_scale", "y_scale", "z_scale"):
                    scales[head[0]] = (int(tok[1]), int(tok[2]), float(tok[3]))
                elif head.endswith(("shear_x", "shear_y", "shear_z")):
                    side = head[:2] if head[1] == "_" else ""
                    shears.setdefault(side, {})[head[-1]] = (int(tok[1]), int(tok[2]), float(tok[3]), float(tok[4]))
            elif mode == "verts":
                if version >= 120:
                    raise InputError(
                        f"MakeHuman clothes file {p} uses MakeHuman's version-{version} fitting (four "
                        "reference vertices per garment vertex), which deepcloth does not read."
                    )
                if len(tok) == 1:
                    ref.append([int(tok[0])] * 3)
                    w.append([1.0, 0.0, 0.0])
                    off.append([0.0, 0.0, 0.0])
                elif len(tok) in (6, 9):
                    ref.append([int(x) for x in tok[:3]])
                    w.append([float(x) for x in tok[3:6]])
                    off.append([float(x) for x in tok[6:9]] if len(tok) == 9 else [0.0, 0.0, 0.0])
                else:
                    raise ValueError(f"a binding line has {len(tok)} values (1, 6 or 9 expected)")
            elif mode == "weights":
                int(tok[0]), float(tok[1])  # bone weights: validated, not used
            elif mode == "delete_verts":
                k = 0
                while k < len(tok):
                    if k + 2 < len(tok) and tok[k + 1] == "-":
                        dele.extend(range(int(tok[k]), int(tok[k + 2]) + 1))
                        k += 3
                    else:
                        dele.append(int(tok[k]))
                        k += 1
            # other lines (unknown keywords, data before any section) are ignored, as MakeHuman does
        except (ValueError, IndexError) as err:
            raise InputError(f"MakeHuman clothes file {p} has a malformed line {number} ({err}).") from err
    if not ref:
        raise InputError(f"MakeHuman clothes file {p} binds no vertex (no data lines after 'verts').")
    if re.search(r"[/\\]", obj_file) or obj_file.startswith("."):
        raise InputError(f"MakeHuman clothes file {p} names an OBJ outside its folder.")
    if not Path(obj_file).suffix:
        obj_file += ".obj"
    r = np.asarray(ref, dtype=np.int64)
    if r.min() < 0 or r.max() >= HM08_VERTEX_COUNT:
        raise InputError(f"MakeHuman clothes file {p} binds to vertices the hm08 base mesh does not have.")
    return Mhclo(
        name,
        obj_file,
        r,
        np.asarray(w),
        np.asarray(off),
        scales,
        np.asarray(dele, dtype=np.int64),
        shears or None,
        material,
        version,
    )


def offset_scale(clo: Mhclo, base_vertices: np.ndarray) -> np.ndarray:
    """(3,) per-axis factor MakeHuman applies to the offsets: from the ``x/y/z_scale`` lines
    (|a − b| along the axis over the reference distance), else from the first shear set
    (``shear``, ``l_shear``, ``r_shear``: (b − a) along the axis over (high − low)); 1 on an axis
    with neither."""
    b = np.asarray(base_vertices, dtype=np.float64)
    s = np.ones(3)
    if clo.scales:
        for k, axis in enumerate("xyz"):
            if axis in clo.scales:
                a, c, ref = clo.scales[axis]
                if ref > 0:
                    s[k] = abs(b[a, k] - b[c, k]) / ref
        return s
    for side in ("", "l_", "r_"):
        sh = (clo.shears or {}).get(side)
        if sh:
            for k, axis in enumerate("xyz"):
                if axis in sh:
                    a, c, lo, hi = sh[axis]
                    if hi != lo:
                        s[k] = (b[c, k] - b[a, k]) / (hi - lo)
            return s
    return s


def evaluate_mhclo(clo: Mhclo, base_vertices: np.ndarray) -> np.ndarray:
    """Garment vertices (hm08 coordinates) of a binding on hm08 vertices ``base_vertices``
    (``(19158, 3)``, or a mapping-like array indexed by hm08 vertex id)."""
    b = np.asarray(base_vertices, dtype=np.float64)
    if clo.ref.max() >= len(b) or clo.ref.min() < 0:
        raise InputError(f"The binding of {clo.name} refers to hm08 vertices the base mesh does not have.")
    return np.einsum("nk,nkc->nc", clo.weights, b[clo.ref]) + clo.offsets * offset_scale(clo, b)


# --------------------------------------------------------------------------------------------
# Base mesh
# --------------------------------------------------------------------------------------------


def load_hm08_vertices(path: str | Path | None = None) -> np.ndarray:
    """(19158, 3) hm08 vertices (decimetres, Y up): from a ``base_hm08.obj`` or an ``.npz`` with
    ``position`` (all vertices, or those listed in ``index``; the others NaN). Default: the shipped
    ``hm08_vertices.npz`` (all of them)."""
    p = Path(HM08_FILE if path is None else path)
    if p.suffix == ".npz":
        if not p.is_file():
            raise MissingInputError(f"hm08 vertex file {p} does not exist.")
        try:
            with np.load(p, allow_pickle=False) as z:
                pos = z["position"].astype(np.float64)
                idx = z["index"].astype(np.int64) if "index" in z.files else np.arange(len(pos))
        except (OSError, ValueError, KeyError) as err:
            raise InputError(f"hm08 vertex file {p} is not a vertex table ({err}).") from err
        if pos.shape != (len(idx), 3) or (len(idx) and (idx.min() < 0 or idx.max() >= HM08_VERTEX_COUNT)):
            raise InputError(f"hm08 vertex file {p} does not hold hm08 vertex positions.")
        out = np.full((HM08_VERTEX_COUNT, 3), np.nan)
        out[idx] = pos
        return out
    v = read_obj(p).vertices
    if len(v) != HM08_VERTEX_COUNT:
        raise InputError(f"{p} has {len(v)} vertices; the hm08 base mesh has {HM08_VERTEX_COUNT}.")
    return v


def write_hm08_vertices(base_obj: str | Path, out: str | Path) -> int:
    """Write all vertices of MakeHuman's ``base_hm08.obj`` (``position``, (19158, 3) float64,
    decimetres, Y up) to an .npz: how ``deepcloth/data/makehuman/hm08_vertices.npz`` is made.
    Returns the number of vertices written."""
    h = load_hm08_vertices(base_obj)
    np.savez_compressed(Path(out), position=h)
    return int(len(h))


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

    def take(self, index: np.ndarray) -> SurfaceBinding:
        """The binding of the garment vertices ``index`` only."""
        i = np.asarray(index, dtype=np.int64)
        return SurfaceBinding(self.face[i], self.bary[i], self.local[i], self.weight[i], self.body_faces)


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
# Outfits: where their files are
# --------------------------------------------------------------------------------------------

OUTFITS = ("male_casualsuit01", "male_casualsuit02", "male_casualsuit03", "female_casualsuit01", "female_sportsuit01")
"""The bundled outfits (``deepcloth/data/makehuman/clothes/``)."""


def _clothes_root(root: str | Path | None) -> Path:
    base = DATA_DIR / "clothes" if root is None else Path(root).expanduser()
    if not base.is_dir():
        raise MissingInputError(f"MakeHuman clothes folder {base} does not exist.")
    return base


def list_outfits(root: str | Path | None = None) -> list[str]:
    """Names of the outfits in a folder (default: the bundled ones): each sub-folder holding a
    ``.mhclo``, and each ``.mhclo`` directly in the folder (by its stem), sorted."""
    base = _clothes_root(root)
    names = {p.stem for p in base.glob("*.mhclo") if p.is_file()}
    names |= {d.name for d in base.iterdir() if d.is_dir() and any(q.is_file() for q in d.glob("*.mhclo"))}
    return sorted(names)


def find_outfit(outfit: str | Path | None = None, root: str | Path | None = None) -> Path:
    """The ``.mhclo`` file of an outfit: ``root/<outfit>/<outfit>.mhclo`` (or the one ``.mhclo``
    in ``root/<outfit>/``), else ``root/<outfit>.mhclo`` (a folder that directly holds the outfit's
    files). Without ``outfit``, ``root`` must directly hold exactly one ``.mhclo``. ``outfit`` may
    also be the path of a ``.mhclo`` file. ``root`` defaults to the bundled clothes."""
    f = None if outfit is None else Path(outfit).expanduser()
    if f is not None and f.suffix == ".mhclo" and (f.is_file() or len(f.parts) > 1):
        if not f.is_file():
            raise MissingInputError(f"MakeHuman clothes file {f} does not exist.")
        return f
    base = _clothes_root(root)
    if outfit is None:
        direct = sorted(p for p in base.glob("*.mhclo") if p.is_file())
        if len(direct) == 1:
            return direct[0]
        names = list_outfits(base)
        if not names:
            raise MissingInputError(f"{base} holds no MakeHuman outfit (no .mhclo file in it or its sub-folders).")
        raise InputError(f"{base} holds {len(names)} MakeHuman outfits; name one of: {', '.join(names)}.")
    name = str(outfit)
    if not name or name in (".", "..") or re.search(r"[/\\]", name):
        raise InputError(f"MakeHuman outfit name {name!r} must be a folder or file name inside {base}.")
    d = base / name
    if d.is_dir():
        if (d / f"{name}.mhclo").is_file():
            return d / f"{name}.mhclo"
        cands = sorted(p for p in d.glob("*.mhclo") if p.is_file())
        if len(cands) == 1:
            return cands[0]
        if cands:
            raise InputError(
                f"{d} holds several .mhclo files ({', '.join(p.name for p in cands)}); none is {name}.mhclo."
            )
    if (base / f"{name}.mhclo").is_file():
        return base / f"{name}.mhclo"
    found = list_outfits(base)
    raise MissingInputError(
        f"MakeHuman outfit {name!r} not found under {base}"
        + (f" (outfits there: {', '.join(found)})." if found else " (it holds no outfit).")
    )


def outfit_dir(outfit: str, root: str | Path | None = None) -> Path:
    """Folder of an outfit's files (see :func:`find_outfit`)."""
    return find_outfit(outfit, root).parent


def load_outfit_rest(
    outfit: str | Path | None, body=None, root: str | Path | None = None, hm08: np.ndarray | None = None
) -> tuple[ObjMesh, np.ndarray]:
    """The outfit OBJ and its vertices on the default body (Anny frame, A-pose)."""
    path = find_outfit(outfit, root)
    clo = parse_mhclo(path)
    obj = read_obj(path.parent / clo.obj_file)
    if len(obj.vertices) != len(clo.ref):
        raise InputError(
            f"{path.stem}: the OBJ has {len(obj.vertices)} vertices but the binding {len(clo.ref)}; "
            "they must match one to one."
        )
    h = load_hm08_vertices() if hm08 is None else hm08
    rest = hm08_to_anny(evaluate_mhclo(clo, h))
    if not np.isfinite(rest).all():
        raise InputError(f"{path.stem}: its binding needs hm08 vertices the vertex table lacks.")
    return obj, rest


# --------------------------------------------------------------------------------------------
# Splitting an outfit into garment pieces
# --------------------------------------------------------------------------------------------

PIECES = ("upper", "pants", "shorts", "skirt", "dress", "jumpsuit", "shoes")
"""The pieces :func:`split_pieces` returns; all but 'shoes' are ``GarmentType`` names."""


@dataclass(frozen=True)
class BodyLevels:
    """Heights (m, Z up) and the midline of the body an outfit is split on."""

    root: float
    """The pelvis."""
    crotch: float
    """The lowest point of the torso between the legs."""
    knee: float
    midline_x: float = 0.0
    """X of the body's mirror plane (X is the body's left-right axis)."""

    @classmethod
    def from_root(cls, root_z: float, midline_x: float = 0.0) -> BodyLevels:
        """Levels from the pelvis height alone, with the proportions of Anny's default body (crotch
        9.5 cm, knees 44 cm below the pelvis)."""
        r = float(root_z)
        return cls(r, r - 0.095, r - 0.44, float(midline_x))


def body_levels(body, vertices: np.ndarray) -> BodyLevels:
    """The levels of ``body`` standing as ``vertices`` (its default A-pose): pelvis at 52 % of the
    height above the soles (or ``body.rest_joints()[0]``), crotch the lowest torso vertex within
    2 cm of the midline, knees between the lowest thigh and the highest shin vertex (body regions);
    :meth:`BodyLevels.from_root` where the body has no regions."""
    from deepcloth.body.base import REGIONS

    v = np.asarray(vertices, dtype=np.float64)
    mid = float(0.5 * (v[:, 0].min() + v[:, 0].max()))
    root = None
    if hasattr(body, "rest_joints"):
        try:
            root = float(np.asarray(body.rest_joints())[0, 2])
        except (TypeError, ValueError, IndexError):
            root = None
    if root is None:
        root = float(v[:, 2].min() + 0.52 * np.ptp(v[:, 2]))
    reg = getattr(body, "regions", None)
    if reg is None or len(reg) != len(v):
        return BodyLevels.from_root(root, mid)
    reg = np.asarray(reg)
    torso = (reg == REGIONS.index("torso")) & (np.abs(v[:, 0] - mid) < 0.02) & (v[:, 2] < root)
    thigh, shin = reg == REGIONS.index("thigh"), reg == REGIONS.index("shin")
    if not (torso.any() and thigh.any() and shin.any()):
        return BodyLevels.from_root(root, mid)
    knee = 0.5 * (v[thigh, 2].min() + v[shin, 2].max())
    return BodyLevels(root, float(v[torso, 2].min()), float(knee), mid)


def section_spans(vertices: np.ndarray, faces: np.ndarray, z: float) -> np.ndarray:
    """(K, 2) x-extent (min, max) of each connected piece of the mesh's cross-section by the plane
    at height ``z`` (the triangles crossing it, joined through shared vertices)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    above = v[:, 2] > z
    cnt = above[f].sum(1)
    fc = f[(cnt == 1) | (cnt == 2)]
    if len(fc) == 0:
        return np.zeros((0, 2))
    _, lab = components(len(v), fc)
    _, comp = np.unique(lab[fc[:, 0]], return_inverse=True)
    lo = np.full(comp.max() + 1, np.inf)
    hi = np.full(comp.max() + 1, -np.inf)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        va, vb = v[fc[:, a]], v[fc[:, b]]
        m = above[fc[:, a]] != above[fc[:, b]]
        t = (z - va[m, 2]) / (vb[m, 2] - va[m, 2])
        x = va[m, 0] + t * (vb[m, 0] - va[m, 0])
        np.minimum.at(lo, comp[m], x)
        np.maximum.at(hi, comp[m], x)
    return np.stack([lo, hi], 1)


def skirt_like(vertices: np.ndarray, faces: np.ndarray, levels: BodyLevels, margin: float = 0.02) -> bool:
    """True when the mesh is one tube around both legs below the crotch (a skirt, the skirt of a
    dress), false for one tube per leg (trousers, shorts): in at least half of six cross-sections
    from 4 cm below the crotch down to the mesh's hem, a connected piece of the section crosses the
    body's midline by more than ``margin`` on both sides (a leg's tube stays on its side). A mesh
    ending less than 5 cm below the crotch has no such sections and is not skirt-like."""
    v = np.asarray(vertices, dtype=np.float64)
    used = np.unique(np.asarray(faces))
    bottom = float(v[used, 2].min())
    if bottom > levels.crotch - 0.05:
        return False
    zs = np.linspace(levels.crotch - 0.04, bottom + 0.01, 6)
    mid = levels.midline_x
    hits = 0
    for z in zs:
        s = section_spans(v, faces, float(z))
        hits += bool(((s[:, 0] < mid - margin) & (s[:, 1] > mid + margin)).any())
    return 2 * hits >= len(zs)


def split_pieces(
    vertices: np.ndarray, faces: np.ndarray, root_z: float | None = None, *, levels: BodyLevels | None = None
) -> list[tuple[str, np.ndarray]]:
    """Split an outfit into garment pieces by connected components. A component lying below the
    upper shin (its top under ``knee − 10 cm``) is footwear ('shoes', not a garment type). One
    running from the chest (30 cm above the pelvis) to more than 5 cm below the crotch is a
    'dress' when it is :func:`skirt_like` below the crotch, else a 'jumpsuit' (a shirt sewn to its
    trousers), and takes every other garment component with it. Otherwise a component goes to
    'upper' when most of it is above the pelvis, else to 'skirt' when skirt-like or to the legwear
    ('pants', or 'shorts' when it ends above ``knee − 10 cm``). ``levels`` (see :func:`body_levels`)
    defaults to :meth:`BodyLevels.from_root` of ``root_z`` with the midline at the outfit's centre.
    Returns (piece, sorted face indices), in the order of :data:`PIECES`."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if levels is None:
        if root_z is None:
            raise InputError("split_pieces needs the pelvis height (root_z) or the body's levels.")
        levels = BodyLevels.from_root(root_z, float(0.5 * (v[:, 0].min() + v[:, 0].max())))
    _, lab = components(len(v), f)
    face_lab = lab[f[:, 0]]
    groups: dict[str, list[np.ndarray]] = {p: [] for p in PIECES}
    legwear = []
    whole_kinds = []
    for k in np.unique(face_lab):
        c = np.flatnonzero(face_lab == k)
        z = v[np.unique(f[c])][:, 2]
        if z.max() < levels.knee - 0.1:
            groups["shoes"].append(c)
        elif z.max() > levels.root + 0.3 and z.min() < levels.crotch - 0.05:
            kind = "dress" if skirt_like(v, f[c], levels) else "jumpsuit"
            whole_kinds.append(kind)
            groups[kind].append(c)
        elif np.median(z) > levels.root:
            groups["upper"].append(c)
        elif skirt_like(v, f[c], levels):
            groups["skirt"].append(c)
        else:
            legwear.append(c)
    out = []
    if whole_kinds:
        kind = "dress" if "dress" in whole_kinds else "jumpsuit"
        rest = [c for p in PIECES if p != "shoes" for c in groups[p]] + legwear
        out.append((kind, np.sort(np.concatenate(rest))))
    else:
        if legwear:
            fl = np.sort(np.concatenate(legwear))
            zmin = v[np.unique(f[fl])][:, 2].min()
            groups["pants" if zmin < levels.knee - 0.1 else "shorts"].append(fl)
        out = [(p, np.sort(np.concatenate(groups[p]))) for p in PIECES if p != "shoes" and groups[p]]
    if groups["shoes"]:
        out.append(("shoes", np.sort(np.concatenate(groups["shoes"]))))
    return out


# --------------------------------------------------------------------------------------------
# Layers
# --------------------------------------------------------------------------------------------


def _covered(points, gv, gf, bv, bf, reach, gap, own):
    """Which points have another layer of the garment above them along the body's normal: a hit
    within ``reach`` on a triangle facing along the normal (|cos| > 0.5), not one of the point's
    own triangles (``own(ray, prim)``), lying farther from the body than the point by at least half
    the distance travelled (the same body place, not another limb's garment across a gap)."""
    cl = closest_points(bv, bf, points)
    _, fr = _frames(bv, bf, cl.face, cl.bary)
    n = fr[..., 2]
    height = cl.signed()
    ray, t, prim, _, _ = MeshScene(gv, gf).cast_all(points + gap * n, n, reach)
    fn = face_normals(gv, gf)
    hit = points[ray] + (gap + t)[:, None] * n[ray]
    hit_height = closest_points(bv, bf, hit).signed()
    ok = (np.abs(np.einsum("ij,ij->i", fn[prim], n[ray])) > 0.5) & (hit_height > height[ray] + 0.5 * (gap + t))
    ok &= ~own(ray, prim)
    out = np.zeros(len(points), dtype=bool)
    out[ray[ok]] = True
    return out


def inner_layer_faces(
    vertices: np.ndarray,
    faces: np.ndarray,
    body_vertices: np.ndarray,
    body_faces: np.ndarray,
    *,
    reach: float = 0.05,
    gap: float = 1e-3,
) -> np.ndarray:
    """(F,) bool: the garment triangles hidden under another layer of the same garment (a collar
    folded over, the underlap of a placket, a shirt under an open jacket). A triangle is hidden
    when the ray along the body's smooth normal from its centre and from each of its corners
    (starting ``gap`` outward) meets another part of the garment within ``reach`` that faces along
    the normal and lies farther from the body (:func:`_covered`). Triangles at the edge of the outer
    layer, only partly covered, stay. The garment and body are given in the same pose (the T-pose
    the maps are encoded in)."""
    gv = np.asarray(vertices, dtype=np.float64)
    gf = np.asarray(faces, dtype=np.int64)
    bv = np.asarray(body_vertices, dtype=np.float64)
    bf = np.asarray(body_faces, dtype=np.int64)
    centre = _covered(
        gv[gf].mean(1), gv, gf, bv, bf, reach, gap, lambda r, p: (gf[p][:, :, None] == gf[r][:, None, :]).any((1, 2))
    )
    corner = _covered(gv, gv, gf, bv, bf, reach, gap, lambda r, p: (gf[p] == r[:, None]).any(1))
    return centre & corner[gf].all(1)


# --------------------------------------------------------------------------------------------
# Garments
# --------------------------------------------------------------------------------------------

LAYERS = ("outer", "split", "all")
"""What :func:`load_garments` does with a piece's hidden layers: drop them (the outer surface a
scan sees, default), return them as a garment of their own (``<piece>_inner``), or keep them."""


@dataclass
class MakeHumanGarment:
    """One garment piece of a MakeHuman outfit, bound to a body model's surface."""

    name: str
    """'<outfit>/<piece>', piece a ``GarmentType`` name (upper, pants, shorts, skirt, dress,
    jumpsuit), with ``_inner`` for a hidden layer kept apart."""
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

    def subset(self, face_mask: np.ndarray, name: str | None = None) -> MakeHumanGarment:
        """The garment made of the triangles in ``face_mask`` (unused vertices dropped)."""
        m = np.asarray(face_mask, dtype=bool)
        used = np.unique(self.faces[m])
        remap = np.full(len(self.rest_vertices), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        return MakeHumanGarment(
            self.name if name is None else name,
            self.kind,
            remap[self.faces[m]],
            self.rest_vertices[used],
            self.binding.take(used),
            None if self.face_uvs is None else self.face_uvs[m],
        )


def _outfit_garments(path, stem, base, faces, tpose, levels, hm08, layers):
    from deepcloth.garment.types import GarmentType, Layout

    obj, rest = load_outfit_rest(path, None, None, hm08)
    out = []
    for piece, fidx in split_pieces(rest, obj.faces, levels=levels):
        if piece == "shoes":
            continue  # footwear: not a garment type the representation encodes
        pv, pf = remove_unused(rest, obj.faces[fidx])
        fuv = obj.face_uvs[fidx] if obj.face_uvs is not None else None
        g = MakeHumanGarment(f"{stem}/{piece}", piece, pf, pv, bind_to_surface(pv, base, faces), fuv)
        if layers == "all" or GarmentType(piece).layout != Layout.BODY_ATLAS.value:
            out.append(g)  # cylinder layouts keep the outermost hit themselves
            continue
        hidden = inner_layer_faces(g.binding.apply(tpose), g.faces, tpose, faces)
        if not hidden.any():
            out.append(g)
            continue
        out.append(g.subset(~hidden))
        if layers == "split":
            out.append(g.subset(hidden, f"{stem}/{piece}_inner"))
    return out


def load_garments(
    body,
    outfits=None,
    root: str | Path | None = None,
    hm08: np.ndarray | None = None,
    layers: str = "outer",
) -> list[MakeHumanGarment]:
    """The garment pieces of MakeHuman outfits, bound to ``body``'s surface (Anny). ``outfits``:
    names in ``root`` (any folder, see :func:`find_outfit`; default the bundled clothes) or paths
    of ``.mhclo`` files; default all bundled outfits, or every outfit in ``root``. Pieces come from
    :func:`split_pieces` on the default body's levels; footwear is left out. ``layers`` (see
    :data:`LAYERS`): a body-atlas piece's hidden layers (:func:`inner_layer_faces`, found in the
    T-pose) are dropped by default, kept apart as ``<piece>_inner`` with 'split', or kept with
    'all'. An outfit named explicitly that has no garment piece (only footwear) raises InputError;
    when every outfit of ``root`` is read, such outfits are skipped."""
    if layers not in LAYERS:
        raise InputError(f"layers must be one of {', '.join(LAYERS)}, got {layers!r}.")
    base = anny_default_vertices(body, hm08)
    faces = np.asarray(body.faces, dtype=np.int64)
    levels = body_levels(body, base)
    tpose = np.asarray(body.tpose_vertices(), dtype=np.float64)
    every = outfits is None
    if every:
        outfits = OUTFITS if root is None else list_outfits(root)
    elif isinstance(outfits, (str, Path)):
        outfits = (outfits,)
    out = []
    for outfit in outfits:
        path = find_outfit(outfit, root)
        got = _outfit_garments(path, path.stem, base, faces, tpose, levels, hm08, layers)
        if not got and not every:
            raise InputError(
                f"MakeHuman outfit {path.stem} has no garment the maps encode: it is footwear, "
                "which is not a garment type."
            )
        out.extend(got)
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
