"""Scan repair: a validated :class:`~deepcloth.scan.io.Scan` -> one clean triangle mesh in the
pipeline frame (meters, Z up), plus a report of what every step removed and why.

Meshes go through pymeshlab (merge close vertices, drop duplicate and zero-area faces, repair
non-manifold edges and vertices, quadric edge-collapse decimation to a face budget) and a numpy
connected-component filter (floating pieces below a fraction of the largest piece's area).
Point clouds go through open3d (statistical outlier removal, normal estimation and consistent
orientation, screened Poisson reconstruction with trimming of low-density vertices) and then the
same mesh repair. Every input reaching these libraries has been validated by ``scan.io``.

Every option is a field of :class:`CleanConfig` (the ``cleanup`` section of the pipeline config).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from deepcloth.errors import ConfigError, InputError, StageError
from deepcloth.geometry import mesh as geom
from deepcloth.scan.frame import Frame, detect_frame
from deepcloth.scan.io import Scan

MIN_POINTS = 100
"""A point cloud with fewer points (after outlier removal) cannot be reconstructed."""


@dataclass(frozen=True)
class CleanConfig:
    """Scan cleanup: units and up axis, mesh repair, point-cloud reconstruction."""

    units: Literal["auto", "m", "dm", "cm", "mm"] = "auto"
    """Units of the scan file; auto picks the unit that makes the person 0.5-2.5 m tall."""
    up: Literal["auto", "+x", "-x", "+y", "-y", "+z", "-z"] = "auto"
    """Up axis of the scan file; auto detects it from the body's shape (feet wider than the head)."""
    target_faces: int = 200_000
    """Decimate meshes with more faces than this (quadric edge collapse); 0 keeps every face."""
    prethin_faces: int = 1_000_000
    """Meshes with more faces than this are first thinned by fast quadric simplification (seconds and
    linear memory) to about twice target_faces, before repair and the careful decimation; 0 never thins."""
    merge_distance_mm: float = 0.1
    """Vertices closer than this (millimetres) are merged into one."""
    min_component_fraction: float = 0.01
    """Floating pieces whose surface area is below this fraction of the largest piece are removed."""
    outlier_nb_neighbors: int = 20
    """Point clouds: neighbours used by statistical outlier removal (0 disables it)."""
    outlier_std_ratio: float = 2.0
    """Point clouds: points farther than this many standard deviations of the mean neighbour
    distance are outliers."""
    normal_neighbors: int = 30
    """Point clouds without normals: neighbours used to estimate and orient normals."""
    poisson_depth: int = 9
    """Point clouds: octree depth of the Poisson reconstruction (9 resolves about 4 mm on a person)."""
    poisson_density_quantile: float = 0.02
    """Point clouds: Poisson vertices below this quantile of the sample density are trimmed away."""
    max_points: int = 300_000
    """Point clouds with more points are evenly thinned to about this many before reconstruction."""

    def validate(self) -> None:
        """Raise ConfigError naming the ``cleanup`` key of the first out-of-range option."""
        if self.target_faces < 0 or (0 < self.target_faces < 100):
            raise ConfigError(f"cleanup.target_faces must be 0 (keep all) or at least 100; got {self.target_faces}.")
        if self.prethin_faces < 0 or (0 < self.prethin_faces < 2 * self.target_faces):
            raise ConfigError(
                f"cleanup.prethin_faces must be 0 (never) or at least twice cleanup.target_faces; got {self.prethin_faces}."
            )
        if not 0 <= self.merge_distance_mm <= 100:
            raise ConfigError(f"cleanup.merge_distance_mm must be in [0, 100]; got {self.merge_distance_mm}.")
        if not 0 <= self.min_component_fraction < 1:
            raise ConfigError(f"cleanup.min_component_fraction must be in [0, 1); got {self.min_component_fraction}.")
        if self.outlier_nb_neighbors < 0 or self.outlier_std_ratio <= 0:
            raise ConfigError("cleanup.outlier_nb_neighbors must be >= 0 and cleanup.outlier_std_ratio > 0.")
        if self.normal_neighbors < 3:
            raise ConfigError(f"cleanup.normal_neighbors must be at least 3; got {self.normal_neighbors}.")
        if not 5 <= self.poisson_depth <= 12:
            raise ConfigError(f"cleanup.poisson_depth must be in [5, 12]; got {self.poisson_depth}.")
        if not 0 <= self.poisson_density_quantile < 0.5:
            raise ConfigError(
                f"cleanup.poisson_density_quantile must be in [0, 0.5); got {self.poisson_density_quantile}."
            )
        if self.max_points < 1000:
            raise ConfigError(f"cleanup.max_points must be at least 1000; got {self.max_points}.")


@dataclass
class Cleaned:
    """A clean mesh in the pipeline frame with its frame and report."""

    vertices: np.ndarray
    """(V, 3) float64, meters, Z up."""
    faces: np.ndarray
    """(F, 3) int64."""
    normals: np.ndarray
    """(V, 3) float64 unit vertex normals, pointing outwards."""
    colors: np.ndarray | None
    """(V, 3) float64 in [0, 1] or None."""
    frame: Frame
    """User frame -> pipeline frame."""
    report: dict = field(default_factory=dict)
    """What was done: see :func:`clean` and docs/formats.md."""


ProgressFactory = Callable[[str, int | None], Any]


log = logging.getLogger("deepcloth.cleanup")

_DEFAULTS = CleanConfig()
"""The defaults, written once (the point-cloud helpers below take theirs from here)."""


def _step(progress: ProgressFactory | None, name: str):
    return progress(name, None) if progress is not None else nullcontext()


def clean(
    scan: Scan, config: CleanConfig | None = None, *, progress: ProgressFactory | None = None, **overrides: Any
) -> Cleaned:
    """Frame detection + repair (meshes) or reconstruction + repair (point clouds).

    ``config`` defaults to ``CleanConfig()``; keyword ``overrides`` replace single fields of it
    (``clean(scan, poisson_depth=7)``), and the result is validated (ConfigError).
    ``progress(description, total)`` is an optional context-manager factory (the stage passes
    ``ctx.progress``). The report holds, per step, counts of what was removed and wall seconds,
    plus input/output vertex and face counts, the bounding box, units and up axis.
    """
    cfg = dataclasses.replace(config or CleanConfig(), **overrides)
    cfg.validate()
    t_all = time.perf_counter()
    report: dict[str, Any] = {
        "source": str(scan.source),
        "format": scan.format,
        "kind": scan.kind,
        "input_vertices": scan.n_vertices,
        "input_faces": scan.n_faces,
        "read_notes": dict(scan.notes),
        "steps": {},
    }
    steps = report["steps"]
    v, faces, normals_in, colors = scan.vertices, scan.faces, scan.normals, scan.colors
    if scan.kind == "mesh" and cfg.target_faces and cfg.prethin_faces and len(faces) > cfg.prethin_faces:
        with _step(progress, "thinning a large mesh"):
            v, faces, colors = prethin(v, faces, colors, 2 * cfg.target_faces, steps)
        normals_in = None
        clustered = steps["prethin"].get("clustered")
        log.warning(
            "The scan has %s faces: thinned to %s by %sfast quadric simplification before repair "
            "(cleanup.prethin_faces = %s), "
            "then decimated to about %s (cleanup.target_faces).",
            f"{scan.n_faces:,}",
            f"{len(faces):,}",
            f"vertex clustering on a {clustered['voxel_mm']:g} mm grid and " if clustered else "",
            f"{cfg.prethin_faces:,}",
            f"{cfg.target_faces:,}",
        )
    if scan.kind == "points":
        with _step(progress, "removing outlier points"):
            v, normals_in, colors = filter_points(
                v,
                normals_in,
                colors,
                steps,
                outlier_nb_neighbors=cfg.outlier_nb_neighbors,
                outlier_std_ratio=cfg.outlier_std_ratio,
                max_points=cfg.max_points,
            )
    t = time.perf_counter()
    with _step(progress, "detecting units and up axis"):
        frame = detect_frame(v, faces if scan.kind == "mesh" else None, units=cfg.units, up=cfg.up)
    steps["frame"] = {"seconds": round(time.perf_counter() - t, 4)}
    v = frame.apply(v)
    normals_in = frame.rotate_normals(normals_in) if normals_in is not None else None
    if scan.kind == "points":
        with _step(progress, "reconstructing a surface from points"):
            # thinning and outlier removal are done: only normals and Poisson remain
            v, faces, colors = reconstruct_points(
                v,
                normals_in,
                colors,
                steps,
                normal_neighbors=cfg.normal_neighbors,
                poisson_depth=cfg.poisson_depth,
                poisson_density_quantile=cfg.poisson_density_quantile,
                prefiltered=True,
            )
    with _step(progress, "repairing the mesh"):
        v, faces, normals, colors = repair_mesh(
            v,
            faces,
            colors,
            steps,
            merge_distance=cfg.merge_distance_mm * 1e-3,
            min_component_fraction=cfg.min_component_fraction,
            target_faces=cfg.target_faces,
        )
    anchored = frame.anchored(v)
    v = v + (np.asarray(anchored.translation) - np.asarray(frame.translation))
    frame = anchored
    lo, hi = v.min(axis=0), v.max(axis=0)
    report.update(
        {
            "output_vertices": int(len(v)),
            "output_faces": int(len(faces)),
            "bbox_min": [round(float(x), 6) for x in lo],
            "bbox_max": [round(float(x), 6) for x in hi],
            "height_m": round(float(hi[2] - lo[2]), 6),
            "units": frame.units,
            "units_confidence": round(frame.units_confidence, 4),
            "units_source": frame.units_source,
            "up": frame.up,
            "up_confidence": round(frame.up_confidence, 4),
            "up_source": frame.up_source,
            "seconds": round(time.perf_counter() - t_all, 4),
        }
    )
    return Cleaned(v, faces, normals, colors, frame, report)


# ----------------------------------------------------------------------------------------------
# meshes


def _ms_from(v: np.ndarray, f: np.ndarray, colors: np.ndarray | None):
    import pymeshlab

    kw = {}
    if colors is not None:
        kw["v_color_matrix"] = np.concatenate([colors, np.ones((len(colors), 1))], axis=1).astype(np.float64)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(
        pymeshlab.Mesh(
            vertex_matrix=np.ascontiguousarray(v, np.float64), face_matrix=np.ascontiguousarray(f, np.int32), **kw
        )
    )
    return ms


def _counts(ms) -> tuple[int, int]:
    m = ms.current_mesh()
    return int(m.vertex_number()), int(m.face_number())


def _run(ms, steps: dict, name: str, filt: str, **kwargs) -> None:
    """Apply a pymeshlab filter and record the vertex/face count change and wall time."""
    import pymeshlab

    v0, f0 = _counts(ms)
    t = time.perf_counter()
    try:
        getattr(ms, filt)(**kwargs)
    except pymeshlab.PyMeshLabException as err:
        raise StageError(f"pymeshlab step '{name}' failed: {str(err)[:120]}.") from None
    v1, f1 = _counts(ms)
    rec = steps.setdefault(name, {"vertices_removed": 0, "faces_removed": 0, "seconds": 0.0})
    rec["vertices_removed"] += v0 - v1
    rec["faces_removed"] += f0 - f1
    rec["seconds"] = round(rec["seconds"] + time.perf_counter() - t, 4)


def _extract(ms, with_colors: bool):
    m = ms.current_mesh()
    v = np.asarray(m.vertex_matrix(), dtype=np.float64)
    f = np.asarray(m.face_matrix(), dtype=np.int64)
    c = np.asarray(m.vertex_color_matrix(), dtype=np.float64)[:, :3] if with_colors else None
    return v, f, c


def small_components(v: np.ndarray, f: np.ndarray, min_fraction: float) -> tuple[np.ndarray, int]:
    """Boolean face mask of components (connected through shared vertices) whose area is below
    ``min_fraction`` of the largest component's area; and the number of such components."""
    if len(f) == 0:
        return np.zeros(0, bool), 0
    # faces sharing a vertex share all their vertices' component (vertices joined by edges); two
    # edges per face connect its corners, unsorted and repeated (cheaper than the unique edges)
    _, labels = geom.components(len(v), edge_index=np.concatenate([f[:, [0, 1]], f[:, [1, 2]]]))
    flabels = labels[f[:, 0]]
    area = geom.face_areas(v, f)
    uniq, inv = np.unique(flabels, return_inverse=True)
    comp_area = np.bincount(inv, weights=area)
    small = comp_area < min_fraction * comp_area.max()
    return small[inv], int(small.sum())


CLUSTER_VERTICES = 1_000_000
"""A mesh with more than twice this many vertices is first clustered to about this many (see
:func:`prethin`)."""


def _area(v: np.ndarray, f: np.ndarray, chunk: int = 1_000_000) -> float:
    """Total triangle area, a million faces at a time (no per-face array of a huge mesh)."""
    return float(sum(geom.face_areas(v, f[i : i + chunk]).sum() for i in range(0, len(f), chunk)))


def prethin(
    v: np.ndarray, f: np.ndarray, colors: np.ndarray | None, target_faces: int, steps: dict | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Thin a very large mesh to about ``target_faces`` with fast quadric simplification
    (``fast_simplification``, Forstmann's method: seconds for millions of faces, where pymeshlab's
    edge collapse takes minutes and several GB). Its memory grows by ~300 bytes a face (2.7 GB for
    9M faces), so a mesh of more than 2 × ``CLUSTER_VERTICES`` vertices is first clustered
    (open3d's vertex clustering, averaging each voxel's vertices; linear memory) on a grid whose
    voxel leaves about ``CLUSTER_VERTICES`` vertices — finer than anything the decimation to
    ``target_faces`` keeps. Colours follow each kept vertex's nearest input vertex."""
    import fast_simplification

    t = time.perf_counter()
    vin, fin = v, f
    clustered = None
    if len(v) > 2 * CLUSTER_VERTICES:
        import open3d as o3d

        voxel = float(np.sqrt(_area(v, f) / CLUSTER_VERTICES))
        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(np.asarray(v, np.float64)), o3d.utility.Vector3iVector(np.asarray(f, np.int32))
        )
        m = m.simplify_vertex_clustering(voxel_size=voxel, contraction=o3d.geometry.SimplificationContraction.Average)
        v, f = np.asarray(m.vertices), np.asarray(m.triangles)
        del m
        clustered = {"voxel_mm": round(1e3 * voxel, 3), "vertices": int(len(v)), "faces": int(len(f))}
    reduction = 1.0 - min(1.0, float(target_faces) / max(len(f), 1))
    vv, ff = fast_simplification.simplify(
        np.ascontiguousarray(v, np.float32), np.ascontiguousarray(f, np.int32), target_reduction=reduction, agg=4
    )
    vv, ff = np.asarray(vv, np.float64), np.asarray(ff, np.int64)
    if len(ff) == 0:
        raise InputError("The scan has no faces left after thinning it (its triangles are degenerate).")
    cc = None
    if colors is not None:
        from scipy.spatial import cKDTree

        cc = np.asarray(colors)[cKDTree(vin).query(vv)[1]]
    if steps is not None:
        steps["prethin"] = {
            "vertices_removed": int(len(vin) - len(vv)),
            "faces_removed": int(len(fin) - len(ff)),
            "seconds": round(time.perf_counter() - t, 4),
        }
        if clustered is not None:
            steps["prethin"]["clustered"] = clustered
    return vv, ff, cc


def repair_mesh(
    v: np.ndarray,
    f: np.ndarray,
    colors: np.ndarray | None,
    steps: dict | None = None,
    *,
    merge_distance: float = 1e-4,
    min_component_fraction: float = 0.01,
    target_faces: int = 200_000,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Repair a triangle mesh (meters). Returns (vertices, faces, vertex normals, colours) and
    fills ``steps`` with per-step counts and seconds."""
    import pymeshlab

    steps = {} if steps is None else steps
    if len(f) == 0:
        raise InputError("The scan has no faces left to repair.")
    with_colors = colors is not None
    ms = _ms_from(v, f, colors)
    _run(ms, steps, "merge_close_vertices", "meshing_remove_duplicate_vertices")
    if merge_distance > 0:
        _run(
            ms,
            steps,
            "merge_close_vertices",
            "meshing_merge_close_vertices",
            threshold=pymeshlab.PureValue(float(merge_distance)),
        )
    _run(ms, steps, "duplicate_faces", "meshing_remove_duplicate_faces")
    _run(ms, steps, "degenerate_faces", "meshing_remove_null_faces")
    _run(ms, steps, "degenerate_faces", "meshing_remove_unreferenced_vertices")
    # floating pieces
    t = time.perf_counter()
    vv, ff, cc = _extract(ms, with_colors)
    drop, n_small = small_components(vv, ff, min_component_fraction)
    steps["small_components"] = {"components_removed": n_small, "faces_removed": int(drop.sum()), "seconds": 0.0}
    if drop.any():
        ms = _ms_from(vv, ff[~drop], cc)
        before = len(vv)
        ms.meshing_remove_unreferenced_vertices()
        steps["small_components"]["vertices_removed"] = before - _counts(ms)[0]
    else:
        steps["small_components"]["vertices_removed"] = 0
    steps["small_components"]["seconds"] = round(time.perf_counter() - t, 4)
    _run(ms, steps, "non_manifold", "meshing_repair_non_manifold_edges", method="Remove Faces")
    _run(ms, steps, "non_manifold", "meshing_repair_non_manifold_vertices", vertdispratio=0.0)
    _run(ms, steps, "non_manifold", "meshing_remove_unreferenced_vertices")
    nf = _counts(ms)[1]
    if nf == 0:
        raise InputError("The scan has no usable faces left after repair (all were degenerate or non-manifold).")
    if target_faces and nf > target_faces:
        _run(
            ms,
            steps,
            "decimate",
            "meshing_decimation_quadric_edge_collapse",
            targetfacenum=int(target_faces),
            preservenormal=True,
            optimalplacement=True,
            autoclean=True,
            qualitythr=0.3,
        )
        _run(ms, steps, "decimate", "meshing_repair_non_manifold_edges", method="Remove Faces")
        _run(ms, steps, "decimate", "meshing_remove_unreferenced_vertices")
    else:
        steps["decimate"] = {"vertices_removed": 0, "faces_removed": 0, "seconds": 0.0, "skipped": True}
    t = time.perf_counter()
    flipped = 0
    try:
        ms.meshing_re_orient_faces_coherently()
    except pymeshlab.PyMeshLabException:
        pass  # non-orientable pieces keep their orientation
    vv, ff, cc = _extract(ms, with_colors)
    if _signed_volume(vv, ff) < 0:
        ff = ff[:, ::-1].copy()
        flipped = 1
    normals = geom.vertex_normals(vv, ff, default=(0.0, 0.0, 1.0))
    steps["normals"] = {"orientation_flipped": flipped, "seconds": round(time.perf_counter() - t, 4)}
    return vv, ff, normals, cc


def _signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    c = v.mean(axis=0)
    a, b, d = v[f[:, 0]] - c, v[f[:, 1]] - c, v[f[:, 2]] - c
    return float(np.einsum("ij,ij->i", a, np.cross(b, d)).sum() / 6.0)


# ----------------------------------------------------------------------------------------------
# point clouds

ORIENT_POINTS = 20_000
"""Normal orientation runs on at most this many points; the others take the sign of their nearest
oriented neighbour."""


def _viewpoints(pts: np.ndarray) -> np.ndarray:
    """Virtual scanner positions around a standing person (pipeline frame, Z up): 12 azimuths at
    three heights on a cylinder of twice the body's horizontal size, plus one above and one below."""
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = (lo + hi) / 2
    height = max(hi[2] - lo[2], 1e-6)
    radius = 2.0 * max(hi[0] - lo[0], hi[1] - lo[1], 0.5 * height)
    out = []
    for z in (lo[2] + 0.15 * height, lo[2] + 0.55 * height, hi[2] + 0.25 * height):
        for a in np.linspace(0, 2 * np.pi, 12, endpoint=False):
            out.append([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a), z])
    out.append([centre[0], centre[1], hi[2] + 1.5 * height])
    out.append([centre[0], centre[1], lo[2] - 1.5 * height])
    return np.asarray(out)


def _oriented_normals(pcd, normal_neighbors: int) -> np.ndarray:
    """Outward signs for estimated (unsigned) normals, by visibility from virtual viewpoints: a
    point seen from a viewpoint (open3d hidden point removal) has its outward side facing it.
    Points no viewpoint sees take the sign of their nearest seen neighbour."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    pts = np.asarray(pcd.points)
    nrm = np.asarray(pcd.normals).copy()
    n = len(pts)
    idx = np.linspace(0, n - 1, ORIENT_POINTS).astype(np.int64) if n > ORIENT_POINTS else np.arange(n)
    sub_p, sub_n = pts[idx], nrm[idx]
    sub = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sub_p))
    diameter = float(np.linalg.norm(sub_p.max(axis=0) - sub_p.min(axis=0)))
    votes = np.zeros(len(idx))
    for cam in _viewpoints(sub_p):
        try:
            _, seen = sub.hidden_point_removal(cam, diameter * 100.0)
        except RuntimeError:
            continue  # degenerate hull from this viewpoint
        seen = np.asarray(seen, dtype=np.int64)
        if not len(seen):
            continue
        to_cam = cam - sub_p[seen]
        to_cam /= np.linalg.norm(to_cam, axis=1, keepdims=True)
        votes[seen] += np.einsum("ij,ij->i", sub_n[seen], to_cam)
    voted = np.abs(votes) > 1e-9
    if not voted.any():
        # no viewpoint saw anything usable: fall back to pointing away from the vertical axis
        axis_xy = np.median(sub_p[:, :2], axis=0)
        votes = np.einsum("ij,ij->i", sub_n[:, :2], sub_p[:, :2] - axis_xy)
        voted = np.ones(len(idx), bool)
    sign = np.sign(votes)
    if not voted.all():
        _, near = cKDTree(sub_p[voted]).query(sub_p[~voted], k=1)
        sign[~voted] = sign[voted][near]
    sub_n = sub_n * sign[:, None]
    # two passes of neighbourhood agreement fix isolated wrong votes (armpits, crotch)
    _, knn = cKDTree(sub_p).query(sub_p, k=min(11, len(sub_p)))
    for _ in range(2):
        agree = np.einsum("ij,ij->i", sub_n, sub_n[knn[:, 1:]].sum(axis=1))
        sub_n[agree < 0] *= -1
    if n > len(idx):
        _, nearest = cKDTree(sub_p).query(pts, k=1)
        flip = np.einsum("ij,ij->i", nrm, sub_n[nearest]) < 0
        nrm[flip] *= -1
        return nrm
    return sub_n


def filter_points(
    points: np.ndarray,
    normals: np.ndarray | None,
    colors: np.ndarray | None,
    steps: dict | None = None,
    *,
    outlier_nb_neighbors: int = _DEFAULTS.outlier_nb_neighbors,
    outlier_std_ratio: float = _DEFAULTS.outlier_std_ratio,
    max_points: int = _DEFAULTS.max_points,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Even thinning to ``max_points`` and statistical outlier removal (open3d). Both are
    scale-free, so this runs in the user's units, before the frame is detected (stray points
    would otherwise distort the extents used for units and up axis)."""
    import open3d as o3d

    steps = {} if steps is None else steps
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    pcd = _pcd(points, normals, colors)
    n0 = len(pcd.points)
    t = time.perf_counter()
    if n0 > max_points:
        pcd = pcd.uniform_down_sample(int(np.ceil(n0 / max_points)))
    steps["downsample"] = {"points_removed": n0 - len(pcd.points), "seconds": round(time.perf_counter() - t, 4)}
    t = time.perf_counter()
    n1 = len(pcd.points)
    if outlier_nb_neighbors > 0 and n1 > outlier_nb_neighbors + 1:
        pcd, _ = pcd.remove_statistical_outlier(
            nb_neighbors=int(outlier_nb_neighbors), std_ratio=float(outlier_std_ratio)
        )
    steps["outliers"] = {"points_removed": n1 - len(pcd.points), "seconds": round(time.perf_counter() - t, 4)}
    if len(pcd.points) < MIN_POINTS:
        raise InputError(f"The point cloud has only {len(pcd.points)} usable points; at least {MIN_POINTS} are needed.")
    return (
        np.asarray(pcd.points).copy(),
        np.asarray(pcd.normals).copy() if pcd.has_normals() else None,
        np.asarray(pcd.colors).copy() if pcd.has_colors() else None,
    )


def _pcd(points, normals, colors):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, np.float64))
    if colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(np.ascontiguousarray(colors, np.float64))
    return pcd


def reconstruct_points(
    points: np.ndarray,
    normals: np.ndarray | None,
    colors: np.ndarray | None,
    steps: dict | None = None,
    *,
    outlier_nb_neighbors: int = _DEFAULTS.outlier_nb_neighbors,
    outlier_std_ratio: float = _DEFAULTS.outlier_std_ratio,
    normal_neighbors: int = _DEFAULTS.normal_neighbors,
    poisson_depth: int = _DEFAULTS.poisson_depth,
    poisson_density_quantile: float = _DEFAULTS.poisson_density_quantile,
    max_points: int = _DEFAULTS.max_points,
    prefiltered: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Point cloud (meters, Z up) -> triangle mesh (vertices, faces, colours) with open3d:
    :func:`filter_points` (skipped when ``prefiltered``), normals (estimated and oriented when
    missing), screened Poisson, density trimming and a crop to the points' bounding box."""
    import open3d as o3d

    steps = {} if steps is None else steps
    if not prefiltered:
        points, normals, colors = filter_points(
            points,
            normals,
            colors,
            steps,
            outlier_nb_neighbors=outlier_nb_neighbors,
            outlier_std_ratio=outlier_std_ratio,
            max_points=max_points,
        )
    pcd = _pcd(points, normals, colors)
    t = time.perf_counter()
    pts = np.asarray(pcd.points)
    estimated = (
        not pcd.has_normals()
        or not np.isfinite(np.asarray(pcd.normals)).all()
        or (np.linalg.norm(np.asarray(pcd.normals), axis=1) < 1e-6).any()
    )
    if estimated:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=int(normal_neighbors)))
        pcd.normals = o3d.utility.Vector3dVector(_oriented_normals(pcd, normal_neighbors))
    else:
        pcd.normalize_normals()
    steps["normals_estimate"] = {"estimated": bool(estimated), "seconds": round(time.perf_counter() - t, 4)}
    t = time.perf_counter()
    try:
        # one thread: open3d's threaded Poisson does not give the same surface twice (the cache and
        # R27 need the same bytes for the same input), and on a few cores it is no slower
        mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=int(poisson_depth), n_threads=1
        )
    except RuntimeError as err:
        raise StageError(f"Poisson reconstruction failed: {str(err)[:120]}.") from None
    dens = np.asarray(dens)
    nv = len(mesh.vertices)
    if nv == 0:
        raise InputError("Poisson reconstruction of the point cloud produced no surface.")
    if poisson_density_quantile > 0:
        cut = np.quantile(dens, poisson_density_quantile)
        mesh.remove_vertices_by_mask(dens < cut)
    # Poisson closes the surface with a balloon beyond the data: keep what lies near the points
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.01 * np.linalg.norm(hi - lo)
    mesh = mesh.crop(o3d.geometry.AxisAlignedBoundingBox(lo - pad, hi + pad))
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.triangles, dtype=np.int64)
    c = np.clip(np.asarray(mesh.vertex_colors, dtype=np.float64), 0, 1) if mesh.has_vertex_colors() else None
    steps["poisson"] = {
        "vertices": int(len(v)),
        "faces": int(len(f)),
        "vertices_trimmed": int(nv - len(v)),
        "depth": int(poisson_depth),
        "seconds": round(time.perf_counter() - t, 4),
    }
    if len(f) == 0:
        raise InputError("Poisson reconstruction of the point cloud left no faces after density trimming.")
    return v, f, c
