"""ParamNet: reconstruction, interpolation (bi-distance field vs binary mask), editing (PCA vs raw
latent), named edits, and time per garment.

    python bench/paramnet.py [--quick] [--data DIR] [--weights DIR] [--binary DIR] [--json FILE]

``--quick``: the shipped weights (deepcloth/weights) on the committed test garments (data/synth_test)
and the bundled MakeHuman garments. ``--data``: a dataset folder whose ``test`` garments are used
(never trained on). ``--binary``: a folder with ParamNet weights trained with ``--field-target
binary`` (the Fig. 5 ablation), compared on the same interpolations.

Cases ``<group>/<type>`` (groups ``procedural``, ``makehuman``), means over the garments of the type:
``surface_mean`` / ``surface_p99`` / ``surface_max`` (mm, both directions pooled, area-uniform samples:
the decoded code against the garment mesh itself), ``direct_mean`` / ``direct_p99`` (the same for the
maps decoded without the network: the representation's floor), ``mask_iou`` (decoded mask vs the
garment's mask), ``encode_ms`` / ``decode_ms`` (the network, one garment) and ``mesh_ms`` (maps → mesh).
``worst_p99``: the worst garment's p99.

Cases ``interp/<layout>/<field>``: 11-step interpolations between pairs of test garments of one family:
``max_step_area`` (largest single-step change of the mask's area, share of the mean area),
``steps_with_holes`` and ``steps_with_islands`` (masks with more holes or islands than either end,
per interpolation). Cases ``edit/pca`` and ``edit/latent``: one-dimension edits of ±2 standard
deviations, read off the decoded garment with the style probe: ``selectivity`` (largest |Δ| of one
style parameter over the sum of all |Δ|), ``change`` (sum of |Δ|). Cases ``named/<kind>/<param>``:
the named edit asked for ±0.3: ``measured`` (probe change, signed so that + is the asked direction)
and ``others`` (mean |Δ| of the kind's other parameters that the probe reads with val r² ≥ 0.5).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _ms(fn, repeats=3):
    out, times = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, 1000.0 * float(np.median(times))


def _components(binary: np.ndarray) -> int:
    import cv2

    n, _ = cv2.connectedComponents(binary.astype(np.uint8), connectivity=4)
    return int(n - 1)


def mask_shape(mask: np.ndarray, valid: np.ndarray) -> tuple[int, int, int]:
    """(area, islands, holes) of a mask inside the layout's valid texels (a hole: a component of
    the uncovered valid texels that does not reach the valid region's border)."""
    import cv2

    islands = _components(mask)
    free = (valid & ~mask).astype(np.uint8)
    n, lab = cv2.connectedComponents(free, connectivity=4)
    border = valid & ~cv2.erode(valid.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    touching = set(np.unique(lab[border & (free > 0)]).tolist())
    holes = sum(1 for k in range(1, n) if k not in touching)
    return int(mask.sum()), islands, holes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="shipped weights, committed test garments (about a minute)")
    ap.add_argument("--data", default="", help="dataset folder (its test split; default data/synth_test)")
    ap.add_argument(
        "--weights", default=str(ROOT / "deepcloth" / "weights"), help="folder with paramnet_<layout> weights"
    )
    ap.add_argument("--binary", default="", help="folder with binary-mask ParamNet weights (Fig. 5 ablation)")
    ap.add_argument("--samples", type=int, default=20_000, help="area-uniform samples per surface")
    ap.add_argument("--max-garments", type=int, default=0, help="at most this many test garments per type (0: all)")
    ap.add_argument("--json", default="", help="write the records to this file")
    args = ap.parse_args()

    import torch

    from deepcloth.body import load_body
    from deepcloth.garment import makehuman as mh
    from deepcloth.garment import maps_to_mesh, tpose_maps
    from deepcloth.garment.config import DEFAULT_REPRESENTATION
    from deepcloth.garment.metrics import surface_error
    from deepcloth.nets.space import GarmentSpace, valid_texels
    from deepcloth.synth.dataset import read_record, read_shard
    from deepcloth.synth.prepare import garment_maps
    from deepcloth.train.probe import StyleProbe, features

    torch.set_num_threads(max(1, os.cpu_count() or 1))
    records = []

    def rec(case, metric, value, unit):
        records.append(
            {"bench": "paramnet", "case": case, "metric": metric, "value": round(float(value), 4), "unit": unit}
        )

    rec("machine", "loadavg_start", os.getloadavg()[0], "load")
    body = load_body("anny")
    rep = DEFAULT_REPRESENTATION

    def find(folder, name, lay):
        """``folder/name`` or ``folder/<layout>/name`` (what `deepcloth train paramnet --out` writes)."""
        for p in (Path(folder) / name, Path(folder) / lay / name):
            if p.is_file():
                return p
        return None

    lays = ("body_atlas", "cylinder")
    spaces = {
        lay: GarmentSpace.load(find(args.weights, f"paramnet_{lay}.safetensors", lay), layout=lay) for lay in lays
    }
    probes = {lay: StyleProbe.load(p) for lay in lays if (p := find(args.weights, f"probe_{lay}.safetensors", lay))}
    binary = {}
    if args.binary:
        for lay in lays:
            if p := find(args.binary, f"paramnet_{lay}.safetensors", lay):
                binary[lay] = GarmentSpace.load(p, layout=lay)

    # ---- test garments -------------------------------------------------------------------------
    data = Path(args.data) if args.data else ROOT / "data" / "synth_test"
    man = read_record(data / "manifest.json")
    tests = []  # (group, type, name, maps, mesh (v, f), shape, style dict)
    per_type: dict[str, int] = {}
    for s in man["shards"]:
        if s["type"] != "garment" or s.get("split") != "test":
            continue
        if args.max_garments and per_type.get(s["kind"], 0) >= args.max_garments:
            continue
        shard = read_shard(data / s["path"])
        maps = garment_maps(shard, body, rep)
        style = dict(zip([str(n) for n in shard["style_names"]], shard["style_values"].tolist()))
        tests.append(
            (
                "procedural",
                s["kind"],
                Path(s["path"]).stem,
                maps,
                (shard["rest_vertices"], shard["faces"]),
                shard["body_shape"],
                style,
            )
        )
        per_type[s["kind"]] = per_type.get(s["kind"], 0) + 1
    shape0 = np.zeros_like(np.asarray(tests[0][5])) if tests else None
    tv = body.tpose_vertices()
    for g in mh.load_garments(body):
        v, f = np.asarray(g.on_body(tv).vertices), np.asarray(g.on_body(tv).faces)

        class _M:
            vertices, faces = v, f

        maps = tpose_maps(_M, body, kind=g.kind, config=rep)
        tests.append(("makehuman", g.kind, g.name, maps, (v, f), maps.shape, {}))
    del shape0

    # ---- reconstruction -------------------------------------------------------------------------
    rows: dict[tuple[str, str], list[dict]] = {}
    codes = []  # (group, type, name, layout, z, style, shape)
    for group, kind, name, maps, (v, f), shape, style in tests:
        space = spaces[maps.layout]
        z, enc_ms = _ms(lambda: space.encode([maps])[0])
        (m, fd), dec_ms = _ms(lambda: space.decode_arrays(z[None]))
        dec = space.decode(z[None], maps.garment_type, shape, body, rep)[0]
        mesh, mesh_ms = _ms(lambda: maps_to_mesh(dec, body, shape), repeats=1)
        direct = maps_to_mesh(maps, body, shape)
        e = surface_error(v, f, mesh.vertices, mesh.faces, n=args.samples)
        d = surface_error(v, f, direct.vertices, direct.faces, n=args.samples)
        inter = float((dec.mask & maps.mask).sum())
        union = float((dec.mask | maps.mask).sum())
        row = dict(
            surface_mean=e["surface_mean"],
            surface_p99=e["surface_p99"],
            surface_max=e["surface_max"],
            direct_mean=d["surface_mean"],
            direct_p99=d["surface_p99"],
            mask_iou=inter / max(union, 1.0),
            encode_ms=enc_ms,
            decode_ms=dec_ms,
            mesh_ms=mesh_ms,
        )
        rows.setdefault((group, kind), []).append(row)
        for k, val in row.items():
            unit = "ms" if k.endswith("_ms") else "ratio" if k == "mask_iou" else "mm"
            rec(f"{group}/{kind}/{name}", k, val, unit)
        codes.append((group, kind, name, maps.layout, z, style, shape, maps))
    for (group, kind), rs in sorted(rows.items()):
        for k in rs[0]:
            unit = "ms" if k.endswith("_ms") else "ratio" if k == "mask_iou" else "mm"
            rec(f"{group}/{kind}", k, np.mean([r[k] for r in rs]), unit)
        rec(f"{group}/{kind}", "worst_p99", max(r["surface_p99"] for r in rs), "mm")
        rec(f"{group}/{kind}", "garments", len(rs), "count")

    # ---- interpolation: bi-distance vs binary ----------------------------------------------------
    proc = [c for c in codes if c[0] == "procedural"]
    pairs = []
    for lay in ("body_atlas", "cylinder"):
        fam = [c for c in proc if c[3] == lay]
        for a in range(len(fam)):
            for b in range(a + 1, len(fam)):
                pairs.append((fam[a], fam[b]))
    if args.quick:
        pairs = pairs[:6]
    valid = {
        lay: valid_texels(next(c[7] for c in codes if c[3] == lay), body)
        for lay in spaces
        if any(c[3] == lay for c in codes)
    }

    def interp_stats(space, ca, cb):
        za, zb = (space.encode([c[7]])[0] for c in (ca, cb))
        ts = np.linspace(0.0, 1.0, 11)
        _, fds = space.decode_arrays(np.stack([(1 - t) * za + t * zb for t in ts]))
        va = valid[ca[3]]
        shapes = [mask_shape((fd[0] > 0) & va, va) for fd in fds]
        areas = np.array([s[0] for s in shapes], dtype=np.float64)
        step = np.abs(np.diff(areas)).max() / max(areas.mean(), 1.0)
        isl_end = max(shapes[0][1], shapes[-1][1])
        hol_end = max(shapes[0][2], shapes[-1][2])
        return step, sum(s[2] > hol_end for s in shapes), sum(s[1] > isl_end for s in shapes)

    for tag, sp in [("bidistance", spaces)] + ([("binary", binary)] if binary else []):
        for lay in sp:
            st = [interp_stats(sp[lay], ca, cb) for ca, cb in pairs if ca[3] == lay]
            if st:
                a = np.array(st, dtype=np.float64)
                case = f"interp/{lay}/{tag}"
                rec(case, "max_step_area", a[:, 0].mean(), "ratio")
                rec(case, "max_step_area_worst", a[:, 0].max(), "ratio")
                rec(case, "steps_with_holes", a[:, 1].mean(), "count")
                rec(case, "steps_with_islands", a[:, 2].mean(), "count")
                rec(case, "pairs", len(st), "count")

    # ---- editing: PCA vs raw latent, and the named edits -----------------------------------------
    def probe_styles(space, lay, kind, zs, shape):
        m, fd = space.decode_arrays(np.atleast_2d(zs))
        msk = (fd > 0) & valid[lay][None, None]
        return probes[lay].predict(kind, features(m, fd, msk.astype(np.float64)))

    if probes:
        rng = np.random.default_rng(0)
        sel = {"pca": [], "latent": []}
        chg = {"pca": [], "latent": []}
        named: dict[tuple[str, str], list[tuple[float, float]]] = {}
        for _g, kind, _n, lay, z, _st, shape, _m in proc:
            space = spaces[lay]
            if lay not in probes or kind not in probes[lay].kinds:
                continue
            s0 = space.to_s(z)
            base = probe_styles(space, lay, kind, z, shape)[0]
            lat_sd = np.sqrt((space.pca.components**2 * space.pca.std[:, None] ** 2).sum(0))
            dims = min(8, space.pca.dims)
            edited_pca = [space.to_z(s0 + 2.0 * np.eye(space.pca.dims)[k]) for k in range(dims)]
            js = rng.choice(len(z), size=dims, replace=False)
            edited_lat = [z + 2.0 * lat_sd[j] * np.eye(len(z))[j] for j in js]
            for tag, zs in (("pca", edited_pca), ("latent", edited_lat)):
                r2 = probes[lay].kinds[kind]["r2"]
                for st in probe_styles(space, lay, kind, np.stack(zs), shape):
                    d = np.abs(np.array([st[p] - base[p] for p in base if r2.get(p, 0.0) >= 0.5]))
                    chg[tag].append(d.sum())
                    sel[tag].append(d.max() / max(d.sum(), 1e-9))
            pred = space.predict_style(s0, kind)
            for p_name in space.edit_names(kind):
                from deepcloth.nets.space import EDIT_NAMES

                param = EDIT_NAMES.get(p_name, p_name)
                t = 0.3 if pred.get(p_name, 0.5) < 0.5 else -0.3
                s1 = space.edit(s0, kind, [(p_name, t)])
                after = probe_styles(space, lay, kind, space.to_z(s1), shape)[0]
                dp = (after[param] - base[param]) * np.sign(t)
                # the other parameters the probe reads reliably (its val r² ≥ 0.5)
                r2 = probes[lay].kinds[kind]["r2"]
                others = [abs(after[q] - base[q]) for q in base if q != param and r2.get(q, 0.0) >= 0.5]
                named.setdefault((kind, param), []).append((dp, float(np.mean(others)) if others else 0.0))
        for tag in sel:
            if sel[tag]:
                rec(f"edit/{tag}", "selectivity", np.mean(sel[tag]), "ratio")
                rec(f"edit/{tag}", "change", np.mean(chg[tag]), "param")
        for (kind, param), vals in sorted(named.items()):
            a = np.array(vals)
            rec(f"named/{kind}/{param}", "requested", 0.3, "param")
            rec(f"named/{kind}/{param}", "measured", a[:, 0].mean(), "param")
            rec(f"named/{kind}/{param}", "others", a[:, 1].mean(), "param")
        for pr in probes.values():
            for kind, k in pr.kinds.items():
                for p, r2 in k["r2"].items():
                    rec(f"probe/{kind}/{p}", "val_r2", r2, "r2")

    rec("machine", "loadavg_end", os.getloadavg()[0], "load")
    _print(records, f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}")
    if args.json:
        Path(args.json).write_text(json.dumps(records, indent=1) + "\n")


def _print(records, machine):
    by: dict[str, dict[str, float]] = {}
    for r in records:
        by.setdefault(r["case"], {})[r["metric"]] = r["value"]
    print(f"# ParamNet — {machine}")
    print(
        f"{'case':28s} {'n':>3s} {'mean mm':>8s} {'p99 mm':>8s} {'worst p99':>9s} {'direct mean':>11s} {'IoU':>6s} {'enc ms':>7s} {'dec ms':>7s} {'mesh ms':>7s}"
    )
    for case, m in by.items():
        if case.count("/") == 1 and "surface_mean" in m:
            print(
                f"{case:28s} {int(m['garments']):3d} {m['surface_mean']:8.2f} {m['surface_p99']:8.2f} {m['worst_p99']:9.2f} "
                f"{m['direct_mean']:11.2f} {m['mask_iou']:6.3f} {m['encode_ms']:7.1f} {m['decode_ms']:7.1f} {m['mesh_ms']:7.0f}"
            )
    for case, m in by.items():
        if case.startswith("interp/"):
            print(
                f"{case:28s} pairs {int(m['pairs']):3d}: largest step {m['max_step_area']:.3f} of the area (worst {m['max_step_area_worst']:.3f}), "
                f"steps with holes {m['steps_with_holes']:.2f}, with islands {m['steps_with_islands']:.2f}"
            )
    for case, m in by.items():
        if case.startswith("edit/"):
            print(f"{case:28s} selectivity {m['selectivity']:.3f}, total change {m['change']:.3f}")
    for case, m in by.items():
        if case.startswith("named/"):
            print(
                f"{case:28s} asked {m['requested']:+.2f}, measured {m['measured']:+.3f}, others moved {m['others']:.3f}"
            )


if __name__ == "__main__":
    main()
