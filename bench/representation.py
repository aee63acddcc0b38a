"""Garment representation: round trip mesh -> map -> mesh, measured on the surfaces and on the
vertices, against the garment rebound onto Anny and against the artist's mesh; conversion time; and
how well MakeHuman garments bound to Anny follow other poses and shapes.

    python bench/representation.py [--quick] [--res R ...] [--samples N] [--json FILE]

Cases ``<garment>/R<res>``, surface-sampled (``deepcloth.garment.metrics.surface_error``, 100 000
area-uniform samples on each surface): ``surface_mean`` / ``surface_p99`` / ``surface_max`` (mm, both
directions pooled), ``to_rec_*`` (samples of the original to the reconstruction: what the map lost),
``to_orig_*`` (samples of the reconstruction to the original: what it invented), ``area_off_5mm``
(share of the area farther than 5 mm from the other surface, pooled; ``to_rec_`` / ``to_orig_``
per side), ``spurious_boundary_edges`` (boundary edges of the reconstruction not lying within two
local texels of the garment's own boundary, the local texel being the body's there,
``metrics.texel_spacing_at``, at least the atlas's median: tears of any cause;
``spurious_boundary_edges_median_texel`` within two median texels, as first measured), ``longest_edge_mm``,
``bridging_triangles`` (triangles with an edge longer than twice the larger of the body's texel and
the spacing of the map's own samples there, ``metrics.sample_spacing_at``: triangles joining samples
that are not neighbours; ``bridging_off_5mm`` of them reach more than 5 mm off the original;
``bridging_triangles_body_texel`` / ``bridging_body_texel_off_5mm`` against the local body texel
alone, as first measured, which also counts triangles between neighbouring samples of cloth
standing off a thin limb; ``bridging_triangles_median_texel`` against the atlas's median texel). ``artist_*``: the same,
with the reconstruction laid on MakeHuman's default body (the maps decoded on it, same
triangulation) against the artist's mesh as shipped (``.mhclo`` on that body, Anny's frame).
``where_<what>/<place>``: where the flaws lie (``invented``/``lost``: share of that side's area more
than 5 mm off; ``bridging`` (those more than 5 mm off), ``spurious``: counts; ``max``: 1 at the place of the largest distance),
a place being the garment's own edge (``edge@<region>``), a body region, a junction of regions
(``thigh+torso``) or the ``crotch`` (that junction within 5 cm of the body's mid-plane).
The first metrics, kept beside: ``roundtrip_mean`` / ``roundtrip_p99`` (mm, vertex-to-surface,
worse direction), ``vertex_to_rec_mean`` / ``vertex_to_orig_mean`` (what the first bench called
``to_rec_mean`` / ``to_orig_mean``; those names now hold the surface-sampled values), ``seam_tears`` (boundary edges on body seams
farther than two texels from the garment's own boundary), ``extra_boundary`` (any boundary edge
whose midpoint is that far), ``open_seams`` (seam boundary edges running alongside the other side
of their seam, unjoined), ``convert_time`` (s, encode + maps_to_mesh, median), ``unreached_fraction``
(garment vertices no body ray reaches) and ``unreached_to_rec_mean`` (mm, their distance to the
reconstruction).
Cases ``<garment>/posed/R128``: the vertex and surface round trip after posing with a shift map. Cases
``<garment>/follow``: penetration and stretch of the surface binding in the T-pose, a random pose
and another shape.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np


def _median_time(fn, repeats):
    out, times = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--quick",
        action="store_true",
        help="R = 128, every MakeHuman garment and two procedural ones, one repeat, no binding checks (about a minute)",
    )
    ap.add_argument("--res", type=int, nargs="+", default=None, help="resolutions (default 64 128 256; quick 128)")
    ap.add_argument("--samples", type=int, default=100_000, help="area-uniform samples per surface")
    ap.add_argument("--json", default="", help="write the records to this file")
    ap.add_argument(
        "--fill-missed",
        type=int,
        default=None,
        help="passes of the texel nearest-point fallback (default: the library's)",
    )
    args = ap.parse_args()
    import trimesh

    from deepcloth.body import load_body
    from deepcloth.garment import makehuman as mh
    from deepcloth.garment import maps_to_arrays, maps_to_mesh, shift_maps, tpose_maps
    from deepcloth.garment import procedural_simple as ps
    from deepcloth.garment.layout import BodyAtlasLayout, texel_spacing
    from deepcloth.garment.maps import maps_layout
    from deepcloth.garment.mesh_from_map import clear_mesh_cache, map_mesh
    from deepcloth.garment.metrics import (
        boundary_distance,
        bridging_faces,
        distance_summary,
        longest_edge_mm,
        open_seam_edges,
        roundtrip_error,
        sample_spacing_at,
        sampled_surface_distances,
        seam_tears,
        spurious_edges,
        surface_distances,
        surface_error,
        texel_spacing_at,
        triangle_max_distance,
    )

    records = []
    fill = {} if args.fill_missed is None else {"fill_missed": args.fill_missed}

    def rec(case, metric, value, unit):
        records.append(
            {"bench": "representation", "case": case, "metric": metric, "value": round(float(value), 4), "unit": unit}
        )

    rec("machine", "loadavg_start", os.getloadavg()[0], "load")
    body = load_body("anny")
    tv = body.tpose_vertices()
    garments = mh.load_garments(body)
    cases = [(g.name, g.on_body(tv), g.kind, None, g) for g in garments]
    cases += [
        ("procedural/tshirt_shell", ps.tshirt_shell(body), "tshirt", None, None),
        ("procedural/skirt_cone", ps.skirt_cone(body), "skirt", None, None),
    ]
    if not args.quick:
        cases += [
            ("procedural/pants_shell", ps.pants_shell(body), "pants", None, None),
            ("procedural/shorts_shell", ps.pants_shell(body, hem=-0.45), "shorts", None, None),
            ("procedural/skirt_cone_on_atlas", ps.skirt_cone(body), "skirt", "body_atlas", None),
        ]
    resolutions = tuple(args.res) if args.res else ((128,) if args.quick else (64, 128, 256))
    repeats = 1 if args.quick else 3
    lay = BodyAtlasLayout(body)
    spacing = {r: texel_spacing(lay, tv, r) for r in resolutions}
    for r in resolutions:
        rec("anny_atlas", f"texel_size_R{r}", spacing[r] * 1000, "mm")
    artist_body = mh.anny_default_vertices(body)
    where = _Places(body, tv)
    for name, mesh, kind, layout, g in cases:
        for r in resolutions:

            def convert():
                maps = tpose_maps(mesh, body, kind=kind, resolution=r, layout=layout, **fill)
                clear_mesh_cache()
                return maps, maps_to_mesh(maps, body)

            (maps, out), dt = _median_time(convert, repeats)
            err = roundtrip_error(mesh, out)
            case = f"{name}/R{r}"
            h = spacing[r] if maps.layout == "body_atlas" else 2 * maps.drop_max / r
            # surface-sampled, against the garment as rebound onto Anny (the T-pose reference)
            smp = sampled_surface_distances(mesh.vertices, mesh.faces, out.vertices, out.faces, args.samples)
            for k, val in distance_summary(smp).items():
                rec(case, k, val, "ratio" if "area_off" in k else "mm")
            lo = maps_layout(maps, body)
            body_texel = texel_spacing_at(lo, tv, r, out.visual.uv)
            local = np.maximum(body_texel, h)
            spur = spurious_edges(mesh, out, 2 * local)
            rec(case, "spurious_boundary_edges", len(spur), "count")
            rec(case, "spurious_boundary_edges_median_texel", len(spurious_edges(mesh, out, 2 * h)), "count")
            rec(case, "longest_edge_mm", longest_edge_mm(out), "mm")
            # the map's own sample spacing: the decoded points of the masked texels
            tvx = map_mesh(maps, body).texel_vertices().reshape(r, r)
            pts = np.full((r, r, 3), np.nan)
            pts[tvx >= 0] = np.asarray(out.vertices)[tvx[tvx >= 0]]
            samples = sample_spacing_at(pts, lo.rasterize(r).island, out.visual.uv)
            bridge = bridging_faces(out, np.maximum(body_texel, samples), k=2)
            rec(case, "bridging_triangles", bridge.sum(), "count")
            off = triangle_max_distance(mesh, out, bridge) > 0.005
            rec(case, "bridging_off_5mm", off.sum(), "count")
            body_bridge = bridging_faces(out, body_texel, k=2)
            rec(case, "bridging_triangles_body_texel", body_bridge.sum(), "count")
            rec(
                case,
                "bridging_body_texel_off_5mm",
                (triangle_max_distance(mesh, out, body_bridge) > 0.005).sum(),
                "count",
            )
            rec(case, "bridging_triangles_median_texel", bridging_faces(out, h, k=2).sum(), "count")
            if maps.layout == "body_atlas":
                tri = np.asarray(out.vertices)[np.asarray(out.faces)[bridge]]
                for what, pts, weight in (
                    ("invented", smp.b_points[smp.b_to_a > 0.005], 1.0 / len(smp.b_points)),
                    ("lost", smp.a_points[smp.a_to_b > 0.005], 1.0 / len(smp.a_points)),
                    ("bridging", tri[off].mean(1), 1.0),
                    ("spurious", spur.mean(1), 1.0),
                ):
                    for place, cnt in where.count(pts, boundary_distance(mesh, pts) < 2 * h).items():
                        rec(case, f"where_{what}/{place}", cnt * weight, "ratio" if weight < 1 else "count")
                worst = smp.b_points[np.argmax(smp.b_to_a)]
                if smp.a_to_b.max() > smp.b_to_a.max():
                    worst = smp.a_points[np.argmax(smp.a_to_b)]
                for place in where.count(worst[None], boundary_distance(mesh, worst[None]) < 2 * h):
                    rec(case, f"where_max/{place}", 1, "flag")
            # against the artist's mesh: the maps decoded on MakeHuman's default body (A-pose)
            if g is not None and maps.layout == "body_atlas":
                mm = map_mesh(maps, body)
                if not np.array_equal(mm.faces, np.asarray(out.faces)):
                    raise RuntimeError(f"{case}: the cached triangulation is not the reconstruction's")
                av = mm.positions(maps.tpose, lo, artist_body, mode="tpose")
                art = trimesh.Trimesh(av, out.faces, process=False)
                ref = trimesh.Trimesh(g.rest_vertices, g.faces, process=False)
                sa = sampled_surface_distances(ref.vertices, ref.faces, av, out.faces, args.samples)
                for k, val in distance_summary(sa).items():
                    rec(case, f"artist_{k}", val, "ratio" if "area_off" in k else "mm")
                rec(case, "artist_spurious_boundary_edges", len(spurious_edges(ref, art, 2 * local)), "count")
                rec(case, "artist_spurious_boundary_edges_median_texel", len(spurious_edges(ref, art, 2 * h)), "count")
                rec(case, "artist_longest_edge_mm", longest_edge_mm(art), "mm")
            # the first (vertex-based) metrics
            rec(case, "roundtrip_mean", err["mean"], "mm")
            rec(case, "roundtrip_p99", err["p99"], "mm")
            rec(case, "vertex_to_rec_mean", err["to_rec_mean"], "mm")
            rec(case, "vertex_to_orig_mean", err["to_orig_mean"], "mm")
            rec(case, "seam_tears", seam_tears(mesh, out, 2 * h, out.vertex_attributes["seam"] > 0), "count")
            rec(case, "extra_boundary", seam_tears(mesh, out, 2 * h), "count")
            rec(case, "open_seams", open_seam_edges(out, out.vertex_attributes["seam"] > 0, h), "count")
            rec(case, "convert_time", dt, "s")
            unr = ~maps.correspondence.vertex_reached
            rec(case, "unreached_fraction", unr.mean(), "ratio")
            if unr.any():
                d = surface_distances(
                    trimesh.Trimesh(np.asarray(mesh.vertices)[unr], np.zeros((0, 3), int), process=False), out
                )
                rec(case, "unreached_to_rec_mean", 1000 * d.mean(), "mm")
        # posed round trip and binding quality (MakeHuman garments)
        if g is not None:
            rng = np.random.default_rng(7)
            pose = rng.normal(0.0, 0.2, (len(body.bone_names), 3))
            o = body.forward(pose)
            posed = g.binding.apply(o.vertices)
            maps = tpose_maps(mesh, body, kind=kind, resolution=128, **fill)
            shift = shift_maps(maps, posed, body, pose, garment_faces=g.faces, body_output=o)
            f, v, _ = maps_to_arrays(maps, body, pose=pose, shift=shift)
            err = roundtrip_error(trimesh.Trimesh(posed, g.faces, process=False), trimesh.Trimesh(v, f, process=False))
            rec(f"{name}/posed/R128", "roundtrip_mean", err["mean"], "mm")
            rec(f"{name}/posed/R128", "roundtrip_p99", err["p99"], "mm")
            se = surface_error(posed, g.faces, v, f, args.samples)
            for k in ("surface_mean", "surface_p99", "surface_max"):
                rec(f"{name}/posed/R128", k, se[k], "mm")
        if g is not None and not args.quick:
            rv = body.rest_vertices()
            shape = np.clip(body.default_shape() + rng.uniform(-0.3, 0.3, body.shape_size), 0, 1)
            for state, verts, ref in (
                ("tpose", tv, rv),
                ("pose", o.vertices, tv),
                ("shape", body.rest_vertices(shape), rv),
            ):
                q = mh.follow_quality(g, verts, body.faces, ref)
                c = f"{name}/follow/{state}"
                rec(c, "penetrating_fraction", q["penetrating_fraction"], "ratio")
                rec(c, "stretch_p99", q["stretch_p99"], "ratio")
                rec(c, "stretch_max", q["stretch_max"], "ratio")
                rec(c, "body_stretch_p99", q["body_stretch_p99"], "ratio")
            q = mh.follow_quality(g, mh.anny_default_vertices(body), body.faces, mh.anny_default_vertices(body))
            rec(f"{name}/follow/makehuman_default", "penetrating_fraction", q["penetrating_fraction"], "ratio")

    rec("machine", "loadavg_end", os.getloadavg()[0], "load")
    machine = f"{platform.machine()}, {os.cpu_count()} cores"
    _print(records, resolutions, machine)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(records, fh, indent=1)


class _Places:
    """Names where points on a T-posed garment lie: ``edge@<region>`` on the garment's own edge
    (hems, cuffs, neckline, waistband), else the body region of the nearest body vertex, a junction
    ``a+b`` where body vertices of several regions lie within ``radius``, or ``crotch`` for the
    thigh/torso junction within 5 cm of the mid-plane (x = 0)."""

    def __init__(self, body, body_vertices, radius=0.04, cap=5000):
        from scipy.spatial import cKDTree

        from deepcloth.body import REGIONS

        self.v = np.asarray(body_vertices, dtype=np.float64)
        self.tree = cKDTree(self.v)
        self.region = np.asarray(body.regions, dtype=np.int64)
        self.names = REGIONS
        self.radius, self.cap = radius, cap

    def count(self, points, at_edge):
        """{place: number of points} (a subset of ``cap`` points scaled up when there are more)."""
        from collections import Counter

        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        at_edge = np.asarray(at_edge, dtype=bool).reshape(-1)
        if len(p) == 0:
            return {}
        scale = 1.0
        if len(p) > self.cap:
            keep = np.random.default_rng(0).choice(len(p), self.cap, replace=False)
            scale, p, at_edge = len(p) / self.cap, p[keep], at_edge[keep]
        _, nn = self.tree.query(p)
        near = self.tree.query_ball_point(p, self.radius)
        out = Counter()
        for i in range(len(p)):
            main = self.names[self.region[nn[i]]]
            regs = sorted({self.names[k] for k in self.region[near[i]]} | {main})
            if at_edge[i]:
                place = f"edge@{main}"
            elif {"thigh", "torso"} <= set(regs) and abs(p[i, 0]) < 0.05:
                place = "crotch"
            elif len(regs) > 1:
                place = "+".join(regs)
            else:
                place = main
            out[place] += scale
        return dict(out)


def _f(m, key, fmt, scale=1.0):
    return format(scale * m[key], fmt) if key in m else "-"


def _top(m, what, n=3, pct=False):
    items = sorted(((v, k.split("/", 1)[1]) for k, v in m.items() if k.startswith(f"where_{what}/")), reverse=True)
    if not items:
        return "-"
    return ", ".join(f"{k} {100 * v:.1f}" if pct else f"{k} {v:.0f}" for v, k in items[:n])


def _print(records, resolutions, machine):
    by = {}
    for r in records:
        by.setdefault(r["case"], {})[r["metric"]] = r["value"]
    load = by.get("machine", {})
    print(
        f"# representation bench ({machine}; load average {load.get('loadavg_start', float('nan')):.1f} at the start, "
        f"{load.get('loadavg_end', float('nan')):.1f} at the end); mm unless noted; atlas texel size "
        + ", ".join(f"R{r}: {by['anny_atlas'][f'texel_size_R{r}']:.1f}" for r in resolutions)
    )
    rows = [(c, m) for c, m in by.items() if "surface_mean" in m and "/posed/" not in c]
    print()
    print("First (vertex) metrics beside the surface-sampled ones, against the garment rebound onto Anny (T-pose):")
    print()
    print(
        "| garment | R | old mean | old p99 | old seam tears | old extra boundary "
        "| surface mean | surface p99 | surface max | area > 5 mm % | spurious boundary edges | (median texel) "
        "| longest edge | bridging triangles | of them > 5 mm off | (body texel) | (of them > 5 mm off) "
        "| (median texel) | time s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for case, m in rows:
        name, res = case.rsplit("/R", 1)
        print(
            f"| {name} | {res} | {m['roundtrip_mean']:.2f} | {m['roundtrip_p99']:.1f} | {int(m['seam_tears'])} | "
            f"{int(m['extra_boundary'])} | {m['surface_mean']:.2f} | {m['surface_p99']:.1f} | {m['surface_max']:.1f} | "
            f"{100 * m['area_off_5mm']:.2f} | {int(m['spurious_boundary_edges'])} | "
            f"{int(m['spurious_boundary_edges_median_texel'])} | {m['longest_edge_mm']:.1f} | "
            f"{int(m['bridging_triangles'])} | {int(m['bridging_off_5mm'])} | {int(m['bridging_triangles_body_texel'])} | "
            f"{int(m['bridging_body_texel_off_5mm'])} | {int(m['bridging_triangles_median_texel'])} | "
            f"{m['convert_time']:.2f} |"
        )
    print()
    print(
        "Each direction (lost: original -> reconstruction; invented: reconstruction -> original), and against "
        "the artist's mesh (maps decoded on MakeHuman's default body, A-pose):"
    )
    print()
    print(
        "| garment | R | lost mean | lost p99 | lost max | lost > 5 mm % | invented mean | invented p99 | invented max "
        "| invented > 5 mm % | artist mean | artist p99 | artist max | artist > 5 mm % | artist spurious |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for case, m in rows:
        name, res = case.rsplit("/R", 1)
        print(
            f"| {name} | {res} | {m['to_rec_mean']:.2f} | {m['to_rec_p99']:.1f} | {m['to_rec_max']:.1f} | "
            f"{100 * m['to_rec_area_off_5mm']:.2f} | {m['to_orig_mean']:.2f} | {m['to_orig_p99']:.1f} | "
            f"{m['to_orig_max']:.1f} | {100 * m['to_orig_area_off_5mm']:.2f} | {_f(m, 'artist_surface_mean', '.2f')} | "
            f"{_f(m, 'artist_surface_p99', '.1f')} | {_f(m, 'artist_surface_max', '.1f')} | "
            f"{_f(m, 'artist_area_off_5mm', '.2f', 100)} | {_f(m, 'artist_spurious_boundary_edges', '.0f')} |"
        )
    print()
    print("The rest of the first metrics (vertex-based lost / invented, seams, rays that miss):")
    print()
    print(
        "| garment | R | lost (vertices) | invented (vertices) | seam tears | open seams | extra boundary | unreached % | unreached err |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for case, m in rows:
        name, res = case.rsplit("/R", 1)
        print(
            f"| {name} | {res} | {m['vertex_to_rec_mean']:.2f} | {m['vertex_to_orig_mean']:.2f} | {int(m['seam_tears'])} | "
            f"{int(m['open_seams'])} | {int(m['extra_boundary'])} | {100 * m['unreached_fraction']:.1f} | "
            f"{_f(m, 'unreached_to_rec_mean', '.1f')} |"
        )
    print()
    print(
        "Where the flaws lie (body atlas; % of that side's area more than 5 mm off, counts of triangles and edges; "
        "edge@ = the garment's own edge):"
    )
    print()
    print(
        "| garment | R | largest distance at | invented > 5 mm | lost > 5 mm | bridging triangles > 5 mm off | spurious edges |"
    )
    print("|---|---|---|---|---|---|---|")
    for case, m in rows:
        if not any(k.startswith("where_") for k in m):
            continue
        name, res = case.rsplit("/R", 1)
        print(
            f"| {name} | {res} | {_top(m, 'max', 1).rsplit(' ', 1)[0]} | {_top(m, 'invented', pct=True)} | "
            f"{_top(m, 'lost', pct=True)} | {_top(m, 'bridging')} | {_top(m, 'spurious')} |"
        )
    posed = [(c, m) for c, m in by.items() if "/posed/" in c]
    if posed:
        print()
        print("| garment (posed, shift map, R128) | old mean | old p99 | surface mean | surface p99 | surface max |")
        print("|---|---|---|---|---|---|")
        for c, m in posed:
            print(
                f"| {c.split('/posed')[0]} | {m['roundtrip_mean']:.2f} | {m['roundtrip_p99']:.1f} | "
                f"{m['surface_mean']:.2f} | {m['surface_p99']:.1f} | {m['surface_max']:.1f} |"
            )
    fol = [(c, m) for c, m in by.items() if "/follow/" in c and "stretch_p99" in m]
    if fol:
        print()
        print("| garment | state | penetrating % | stretch p99 | stretch max | body stretch p99 |")
        print("|---|---|---|---|---|---|")
        for c, m in fol:
            g, st = c.split("/follow/")
            base = by.get(f"{g}/follow/makehuman_default", {}).get("penetrating_fraction")
            pen = f"{100 * m['penetrating_fraction']:.1f}" + (
                f" (MakeHuman: {100 * base:.1f})" if base is not None else ""
            )
            print(
                f"| {g} | {st} | {pen} | {m['stretch_p99']:.2f} | {m['stretch_max']:.2f} | {m['body_stretch_p99']:.2f} |"
            )


if __name__ == "__main__":
    main()
