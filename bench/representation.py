"""Garment representation: round trip mesh -> map -> mesh, seam tears, conversion time, and how well
MakeHuman garments bound to Anny follow other poses and shapes.

    python bench/representation.py [--quick] [--json FILE]

Cases ``<garment>/R<res>``: ``roundtrip_mean`` / ``roundtrip_p99`` (mm, point-to-surface distances of
both directions pooled: original vertices to the reconstruction and back), ``to_rec_mean`` (mm, what
the map lost), ``to_orig_mean`` (mm, what it invented), ``seam_tears`` (boundary edges on body seams
farther than two texels from the garment's own boundary), ``extra_boundary`` (every boundary edge
that far from the garment's own boundary: holes of any cause), ``open_seams`` (seam boundary edges
running alongside the other side of their seam, unjoined: stitching failures proper),
``convert_time`` (s, encode + maps_to_mesh,
median), ``unreached_fraction`` (garment vertices no body ray reaches) and ``unreached_to_rec_mean``
(mm, their distance to the reconstruction: the cost of the nearest-point fallback).
Cases ``<garment>/posed/R128``: the same after posing with a shift map. Cases ``<garment>/follow``:
penetration and stretch of the surface binding in the T-pose, a random pose and another shape.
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
    ap.add_argument("--quick", action="store_true", help="R = 128 only, three garments, one repeat (about a minute)")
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
    from deepcloth.garment.mesh_from_map import clear_mesh_cache
    from deepcloth.garment.metrics import open_seam_edges, roundtrip_error, seam_tears, surface_distances

    records = []
    fill = {} if args.fill_missed is None else {"fill_missed": args.fill_missed}

    def rec(case, metric, value, unit):
        records.append(
            {"bench": "representation", "case": case, "metric": metric, "value": round(float(value), 4), "unit": unit}
        )

    body = load_body("anny")
    tv = body.tpose_vertices()
    outfits = ("male_casualsuit02", "female_sportsuit01") if args.quick else mh.OUTFITS
    garments = mh.load_garments(body, outfits=outfits)
    cases = [(g.name, g.on_body(tv), g.kind, None, g) for g in garments]
    if args.quick:
        cases = [c for c in cases if c[0] in ("male_casualsuit02/upper", "female_sportsuit01/pants")]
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
    resolutions = (128,) if args.quick else (64, 128, 256)
    repeats = 1 if args.quick else 3
    lay = BodyAtlasLayout(body)
    spacing = {r: texel_spacing(lay, tv, r) for r in resolutions}
    for r in resolutions:
        rec("anny_atlas", f"texel_size_R{r}", spacing[r] * 1000, "mm")
    for name, mesh, kind, layout, g in cases:
        for r in resolutions:

            def convert():
                maps = tpose_maps(mesh, body, kind=kind, resolution=r, layout=layout, **fill)
                clear_mesh_cache()
                return maps, maps_to_mesh(maps, body)

            (maps, out), dt = _median_time(convert, repeats)
            err = roundtrip_error(mesh, out)
            case = f"{name}/R{r}"
            rec(case, "roundtrip_mean", err["mean"], "mm")
            rec(case, "roundtrip_p99", err["p99"], "mm")
            rec(case, "to_rec_mean", err["to_rec_mean"], "mm")
            rec(case, "to_orig_mean", err["to_orig_mean"], "mm")
            h = spacing[r] if maps.layout == "body_atlas" else 2 * maps.drop_max / r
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

    machine = f"{platform.machine()}, {os.cpu_count()} cores"
    _print(records, resolutions, machine)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(records, fh, indent=1)


def _print(records, resolutions, machine):
    by = {}
    for r in records:
        by.setdefault(r["case"], {})[r["metric"]] = r["value"]
    print(
        f"# representation bench ({machine}); mm unless noted; atlas texel size "
        + ", ".join(f"R{r}: {by['anny_atlas'][f'texel_size_R{r}']:.1f}" for r in resolutions)
    )
    print()
    print(
        "| garment | R | mean | p99 | lost (to rec) | invented (to orig) | seam tears | open seams | extra boundary | unreached % | unreached err | time s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for case, m in by.items():
        if "roundtrip_mean" not in m or "/posed/" in case:
            continue
        name, res = case.rsplit("/R", 1)
        ue = f"{m['unreached_to_rec_mean']:.1f}" if "unreached_to_rec_mean" in m else "-"
        print(
            f"| {name} | {res} | {m['roundtrip_mean']:.2f} | {m['roundtrip_p99']:.1f} | {m['to_rec_mean']:.2f} | {m['to_orig_mean']:.2f} | "
            f"{int(m['seam_tears'])} | {int(m['open_seams'])} | {int(m['extra_boundary'])} | {100 * m['unreached_fraction']:.1f} | {ue} | {m['convert_time']:.2f} |"
        )
    posed = [(c, m) for c, m in by.items() if "/posed/" in c]
    if posed:
        print()
        print("| garment (posed, shift map, R128) | mean | p99 |")
        print("|---|---|---|")
        for c, m in posed:
            print(f"| {c.split('/posed')[0]} | {m['roundtrip_mean']:.2f} | {m['roundtrip_p99']:.1f} |")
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
