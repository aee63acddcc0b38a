"""The ``prepare`` step: simulated shards -> training-ready map tensors, so that training code
never touches a mesh.

For a dataset folder (``deepcloth.synth.dataset``, after ``deepcloth synth manifest``) and a
representation config it writes, under ``prepared/<key>/`` where ``key`` hashes that config::

    index.json                 the config, its key, and every prepared item (split, kind, layout,
                               frames, sha256 of the file and of the shard it came from)
    garments/g00012.npz        T-pose maps of the draped garment: tpose (C, R, R), field (1, R, R),
                               mask (1, R, R) (``deepcloth.garment.tensors``), body_shape, style
    sequences/g00012_s01.npz   per frame: shift (T, 3, R, R), body (T, 6, R, R) — posed body
                               position relative to the root joint and normal on the body atlas —,
                               root (T, 3), pose, translation; its record (.json) holds the
                               round trip: the maps decoded back to a mesh, per frame, against
                               the simulated garment (surface samples both ways, mm)

Each item is keyed by its source shard's sha256, the config and ``PREPARE_VERSION``; items already
prepared with the same key are skipped, so the step is resumable, and changing the representation
config prepares into another folder and leaves the old one intact.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from deepcloth.errors import InputError, MissingInputError
from deepcloth.garment.config import DEFAULT_REPRESENTATION, RepresentationConfig
from deepcloth.garment.maps import GarmentMaps, shift_maps, tpose_maps
from deepcloth.garment.tensors import body_arrays, maps_arrays, shift_to_tensor
from deepcloth.synth.dataset import read_record, read_shard, sha256_file, spec_hash, write_record, write_shard

PREPARE_VERSION = 2
"""Bumped when what ``prepare`` writes changes meaning."""


def config_key(cfg: RepresentationConfig) -> str:
    """Short hash of a representation config (and of this step's version)."""
    return spec_hash(dict(representation=asdict(cfg), version=PREPARE_VERSION))


def prepared_dir(root: str | Path, cfg: RepresentationConfig = DEFAULT_REPRESENTATION) -> Path:
    """Where the tensors of ``root`` under ``cfg`` are (``prepared/r<R>-<key>``)."""
    return Path(root) / "prepared" / f"r{cfg.resolution}-{config_key(cfg)}"


def _garment_mesh(shard: dict):
    import trimesh

    return trimesh.Trimesh(shard["rest_vertices"].astype(np.float64), shard["faces"].astype(np.int64), process=False)


def garment_maps(shard: dict, body, cfg: RepresentationConfig) -> GarmentMaps:
    """The T-pose maps (with correspondence) of a garment shard's draped rest mesh on its body."""
    return tpose_maps(
        _garment_mesh(shard), body, shard["body_shape"].astype(np.float64), kind=str(shard["kind"]), config=cfg
    )


def garment_tensors(maps: GarmentMaps, shard: dict) -> dict[str, np.ndarray]:
    """What a prepared garment file holds."""
    out = maps_arrays(maps)
    out.update(
        kind=np.array(maps.garment_type),
        layout=np.array(maps.layout),
        split=shard["split"],
        body_shape=shard["body_shape"],
        style_names=shard["style_names"],
        style_values=shard["style_values"],
    )
    return out


def sequence_tensors(maps: GarmentMaps, seq: dict, body, cfg: RepresentationConfig) -> dict[str, np.ndarray]:
    """What a prepared sequence file holds: shift and posed-body maps of every frame."""
    shape = seq["body_shape"].astype(np.float64)
    pose, trans = seq["pose"].astype(np.float64), seq["translation"].astype(np.float64)
    out = body.forward(pose, shape, trans)
    root = np.asarray(out.joints, dtype=np.float64)[:, 0, :]
    shift = shift_maps(
        maps,
        seq["garment_vertices"].astype(np.float64),
        body,
        pose,
        shape,
        trans,
        garment_faces=seq["faces"].astype(np.int64),
        body_output=out,
    )
    return dict(
        shift=shift_to_tensor(shift).numpy(),
        body=body_arrays(body, out.vertices, root, cfg),
        root=root.astype(np.float32),
        pose=seq["pose"],
        translation=seq["translation"],
        fps=seq["fps"],
        rest_frames=seq["rest_frames"],
        split=seq["split"],
        motion=seq["motion"],
        kind=np.array(maps.garment_type),
        layout=np.array(maps.layout),
    )


ROUNDTRIP_SAMPLES = 2000
"""Surface samples per mesh and frame of the recorded round-trip error."""


def roundtrip_errors(maps: GarmentMaps, seq: dict, tensors: dict, body, samples: int = ROUNDTRIP_SAMPLES) -> dict:
    """The prepared sequence decoded back to a mesh per frame (``maps_to_arrays`` with its shift
    tensor) against the simulated garment: per frame the surface distance both ways, pooled over
    ``samples`` area-uniform samples of each mesh, ``mean`` / ``p99`` / ``max`` in mm (the max also
    takes every vertex), plus the worst frame's figures."""
    from deepcloth.garment.mesh_from_map import maps_to_arrays
    from deepcloth.garment.metrics import surface_error
    from deepcloth.garment.tensors import tensor_to_shift

    pose, trans = seq["pose"].astype(np.float64), seq["translation"].astype(np.float64)
    shape = seq["body_shape"].astype(np.float64)
    f, v, _ = maps_to_arrays(maps, body, shape, pose, trans, shift=tensor_to_shift(tensors["shift"]))
    sim = seq["garment_vertices"].astype(np.float64)
    faces = seq["faces"].astype(np.int64)
    per = [surface_error(sim[k], faces, v[k], f, samples, seed=k) for k in range(len(sim))]
    out = {k: [round(float(e[f"surface_{k}"]), 3) for e in per] for k in ("mean", "p99", "max")}
    out.update(worst_mean=max(out["mean"]), worst_p99=max(out["p99"]), worst_max=max(out["max"]), samples=samples)
    return out


def _done(rec_path: Path, key: str) -> dict | None:
    rec = read_record(rec_path)
    npz = rec_path.with_suffix(".npz")
    if rec is None or rec.get("key") != key or not npz.is_file() or sha256_file(npz) != rec.get("sha256"):
        return None
    return rec


def prepare_dataset(
    root: str | Path,
    cfg: RepresentationConfig = DEFAULT_REPRESENTATION,
    body=None,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Prepare every accepted shard of the manifest of ``root``; returns (and writes) the index.
    ``progress(name)`` is called after each item."""
    root = Path(root)
    man = read_record(root / "manifest.json")
    if man is None:
        raise MissingInputError(f"{str(root)!r} has no manifest.json; run `deepcloth synth manifest` first.")
    if body is None:
        from deepcloth.body import BodyConfig, load_body

        body = load_body(BodyConfig())  # the one rig: the body align fits, motions drive, data is simulated on
    out = prepared_dir(root, cfg)
    ck = config_key(cfg)
    shards = man.get("shards", [])
    by_garment: dict[int, dict] = {}
    for s in shards:
        entry = by_garment.setdefault(int(s["garment"]), {"garment": None, "sequences": []})
        if s["type"] == "garment":
            entry["garment"] = s
        else:
            entry["sequences"].append(s)
    index = dict(version=PREPARE_VERSION, key=ck, representation=asdict(cfg), garments=[], sequences=[])
    for gi in sorted(by_garment):
        entry = by_garment[gi]
        if entry["garment"] is None:
            raise InputError(f"The manifest of {str(root)!r} lists sequences of garment {gi} but not the garment.")
        maps = None
        items = [("garments", entry["garment"])] + [("sequences", s) for s in entry["sequences"]]
        for sub, s in items:
            name = Path(s["path"]).stem
            key = spec_hash(dict(source=s["sha256"], config=ck))
            rec_path = out / sub / f"{name}.json"
            rec = _done(rec_path, key)
            if rec is None:
                shard_path = root / s["path"]
                if not shard_path.is_file() or sha256_file(shard_path) != s["sha256"]:
                    raise InputError(
                        f"The shard {s['path']} does not match the manifest; rebuild it with "
                        "`deepcloth synth manifest`."
                    )
                shard = read_shard(shard_path)
                if "bone_names" in shard and list(shard["bone_names"]) != list(body.bone_names):
                    raise InputError(
                        f"{s['path']} was simulated on another skeleton than the body model's rig; "
                        "regrow the dataset on the one rig (docs/body.md) or prepare it with the rig it was made on."
                    )
                if maps is None:
                    gshard = shard if sub == "garments" else read_shard(root / entry["garment"]["path"])
                    maps = garment_maps(gshard, body, cfg)
                arrays = garment_tensors(maps, shard) if sub == "garments" else sequence_tensors(maps, shard, body, cfg)
                rec = dict(
                    name=name,
                    key=key,
                    source=s["path"],
                    source_sha256=s["sha256"],
                    split=s.get("split"),
                    kind=s.get("kind"),
                    layout=str(arrays["layout"]),
                    motion=s.get("motion"),
                    frames=int(arrays["shift"].shape[0]) if "shift" in arrays else None,
                    garment=gi,
                    texels=int(maps.mask.sum()),
                )
                if sub == "sequences":
                    rec["roundtrip_mm"] = roundtrip_errors(maps, shard, arrays, body)
                rec["sha256"] = write_shard(rec_path.with_suffix(".npz"), arrays)
                write_record(rec_path, rec)
            index[sub].append(dict(rec, path=f"{sub}/{name}.npz"))
            if progress is not None:
                progress(name)
    write_record(out / "index.json", index)
    return index


def count_items(root: str | Path) -> int:
    """How many items ``prepare_dataset`` visits (for a progress bar)."""
    man = read_record(Path(root) / "manifest.json")
    return 0 if man is None else len(man.get("shards", []))


@dataclass
class PreparedSet:
    """Read side of a prepared folder: the items of a split as torch tensors."""

    folder: Path

    def __post_init__(self):
        self.folder = Path(self.folder)
        index = read_record(self.folder / "index.json")
        if index is None:
            raise MissingInputError(f"{str(self.folder)!r} holds no prepared tensors; run `deepcloth synth prepare`.")
        self.index = index
        self.config = RepresentationConfig(**index["representation"])

    @classmethod
    def of(cls, root: str | Path, cfg: RepresentationConfig = DEFAULT_REPRESENTATION) -> PreparedSet:
        return cls(prepared_dir(root, cfg))

    def items(self, kind: str = "sequences", split: str | None = None, layout: str | None = None) -> list[dict]:
        """Index entries of ``kind`` ('garments' or 'sequences') in a split and layout family."""
        return [
            e
            for e in self.index[kind]
            if (split is None or e["split"] == split) and (layout is None or e["layout"] == layout)
        ]

    def load(self, entry: dict) -> dict:
        """The tensors of one index entry (float arrays as torch tensors, the rest as numpy)."""
        import torch

        data = read_shard(self.folder / entry["path"])
        return {k: torch.from_numpy(v) if v.dtype.kind == "f" and v.ndim >= 3 else v for k, v in data.items()}


def describe(index: dict) -> str:
    """One line for the CLI."""
    frames = sum(e["frames"] or 0 for e in index["sequences"])
    rt = [e["roundtrip_mm"] for e in index["sequences"] if "roundtrip_mm" in e]
    means = [m for r in rt for m in r["mean"]]
    out = dict(garments=len(index["garments"]), sequences=len(index["sequences"]), frames=frames, key=index["key"])
    if means:
        out["roundtrip_mm"] = dict(
            mean_of_frames=round(float(np.mean(means)), 3),
            worst_frame_mean=round(max(r["worst_mean"] for r in rt), 3),
            worst_frame_p99=round(max(r["worst_p99"] for r in rt), 3),
            worst_max=round(max(r["worst_max"] for r in rt), 3),
        )
    return json.dumps(out)
