"""COLMAP: a workspace folder (``dense/fused.ply`` if present) or a sparse model folder
(cameras, images, points3D as .bin or .txt), checked in Python before pycolmap reads it."""

from __future__ import annotations

import shutil
import struct
import tempfile
from pathlib import Path

import numpy as np

from deepcloth.errors import InputError
from deepcloth.extras import require
from deepcloth.scan.io.common import MAX_FILE_BYTES, Scan, finish, is_text

_COLMAP_FILES = ("cameras", "images", "points3D")
_INVALID_POINT3D = (1 << 64) - 1


def _find_sparse(folder: Path) -> Path | None:
    def is_model(p: Path) -> bool:
        return all((p / f"{n}.bin").is_file() for n in _COLMAP_FILES) or all(
            (p / f"{n}.txt").is_file() for n in _COLMAP_FILES
        )

    for cand in (folder, folder / "sparse" / "0", folder / "sparse", folder / "0"):
        if cand.is_dir() and is_model(cand):
            return cand
    sp = folder / "sparse"
    if sp.is_dir():
        for sub in sorted(p for p in sp.iterdir() if p.is_dir()):
            if is_model(sub):
                return sub
    return None


def workspace_files(folder: Path) -> list[Path]:
    """The files ``read_colmap`` reads from a folder: ``[dense/fused.ply]`` (or ``fused.ply``) when
    there is one, else the sparse model's cameras, images and points3D (.bin preferred over .txt);
    InputError when the folder is neither."""
    for fused in (folder / "dense" / "fused.ply", folder / "fused.ply"):
        if fused.is_file():
            return [fused]
    model = _find_sparse(folder)
    if model is None:
        raise InputError(
            f"Scan {folder} is a folder but neither a COLMAP workspace (dense/fused.ply or sparse/0) "
            f"nor a COLMAP sparse model (cameras, images, points3D)."
        )
    ext = ".bin" if all((model / f"{n}.bin").is_file() for n in _COLMAP_FILES) else ".txt"
    return [model / f"{n}{ext}" for n in _COLMAP_FILES]


def read_colmap(folder: Path) -> Scan:
    files = workspace_files(folder)
    if len(files) == 1:
        from deepcloth.scan.io import read_scan  # the dispatcher: fused.ply passes every file check

        scan = read_scan(files[0])
        scan.format = "colmap"
        scan.notes["colmap"] = "dense fused point cloud"
        return scan
    model, ext = files[0].parent, files[0].suffix
    binary = ext == ".bin"
    blobs = {}
    for n in _COLMAP_FILES:
        p = model / f"{n}{ext}"
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise InputError(f"Scan {p} is {size / 1024**3:.1f} GiB, above the limit.")
        blobs[n] = p.read_bytes()
    if binary:
        cams = _colmap_cameras_bin(blobs["cameras"], model / "cameras.bin")
        imgs, refs = _colmap_images_bin(blobs["images"], model / "images.bin")
        point_ids = _colmap_points_bin(blobs["points3D"], model / "points3D.bin", imgs)
    else:
        cams = _colmap_cameras_txt(blobs["cameras"], model / "cameras.txt")
        imgs, refs = _colmap_images_txt(blobs["images"], model / "images.txt")
        point_ids = _colmap_points_txt(blobs["points3D"], model / "points3D.txt", imgs)
    for iid, (cid, _) in imgs.items():
        if cid not in cams:
            raise InputError(f"Scan {model} has image {iid} referring to the missing camera {cid}.")
    missing = refs - point_ids
    if missing:
        raise InputError(f"Scan {model} has images observing {len(missing):,} 3D points that do not exist.")
    if not point_ids:
        raise InputError(f"Scan {model} is a COLMAP sparse model without any 3D points.")
    pycolmap = require("pycolmap")

    # pycolmap reads only the three files validated above, from a private copy
    with tempfile.TemporaryDirectory(prefix="deepcloth-colmap-") as tmp:
        for n in _COLMAP_FILES:
            shutil.copyfile(model / f"{n}{ext}", Path(tmp) / f"{n}{ext}")
        try:
            rec = pycolmap.Reconstruction(tmp)
        except Exception as err:
            raise InputError(f"Scan {model} could not be read by pycolmap ({str(err)[:80]}).") from None
        pts = list(rec.points3D.values())
        if not pts:
            raise InputError(f"Scan {model} is a COLMAP sparse model without any 3D points.")
        v = np.array([p.xyz for p in pts], dtype=np.float64)
        c = np.array([p.color for p in pts], dtype=np.float64) / 255.0
    return finish(
        model,
        "colmap",
        v,
        None,
        c,
        None,
        {"colmap": "sparse model", "colmap_cameras": len(cams), "colmap_images": len(imgs)},
    )


def _camera_param_counts() -> dict[int, int]:
    import pycolmap

    out = {}
    for name, mid in pycolmap.CameraModelId.__members__.items():
        if name == "INVALID":
            continue
        try:
            out[int(mid)] = len(pycolmap.Camera.create_from_model_id(1, mid, 1.0, 10, 10).params)
        except Exception:
            continue
    return out


class _Reader:
    def __init__(self, data: bytes, path: Path):
        self.data, self.pos, self.path = data, 0, path

    def take(self, fmt: str):
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise InputError(f"Scan {self.path} is truncated (COLMAP binary data ends early).")
        vals = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return vals

    def skip(self, nbytes: int):
        if nbytes < 0 or self.pos + nbytes > len(self.data):
            raise InputError(f"Scan {self.path} is truncated (COLMAP binary data ends early).")
        self.pos += nbytes

    def count(self, what: str, min_bytes_each: int) -> int:
        (n,) = self.take("<Q")
        if n * min_bytes_each > len(self.data) - self.pos:
            raise InputError(f"Scan {self.path} declares {n:,} {what} but is too short to hold them.")
        return n


def _colmap_cameras_bin(data: bytes, path: Path) -> dict[int, int]:
    counts = _camera_param_counts()
    r = _Reader(data, path)
    cams = {}
    for _ in range(r.count("cameras", 24)):
        cid, model, w, h = r.take("<IiQQ")
        if model not in counts:
            raise InputError(f"Scan {path} has camera {cid} with the unknown model id {model}.")
        _add_camera(cams, cid, model, w, h, r.take(f"<{counts[model]}d"), path)
    return cams


def _add_camera(cams: dict[int, int], cid: int, model: int, w: int, h: int, params, path: Path) -> None:
    """The checks every COLMAP camera entry passes (binary or text), then record it."""
    if not (0 < w < 1 << 20 and 0 < h < 1 << 20):
        raise InputError(f"Scan {path} has camera {cid} with the bad size {w}x{h}.")
    if not np.isfinite(params).all():
        raise InputError(f"Scan {path} has camera {cid} with non-finite parameters.")
    if cid in cams:
        raise InputError(f"Scan {path} lists camera {cid} twice.")
    cams[cid] = model


def _colmap_images_bin(data: bytes, path: Path) -> tuple[dict[int, tuple[int, int]], set[int]]:
    r = _Reader(data, path)
    imgs: dict[int, tuple[int, int]] = {}
    refs: set[int] = set()
    for _ in range(r.count("images", 73)):
        vals = r.take("<I7dI")
        iid, pose, cid = vals[0], vals[1:8], vals[8]
        if not np.isfinite(pose).all():
            raise InputError(f"Scan {path} has image {iid} with a non-finite pose.")
        end = data.find(b"\x00", r.pos, r.pos + 4096)
        if end < 0:
            raise InputError(f"Scan {path} has image {iid} with an unterminated name.")
        r.skip(end + 1 - r.pos)
        (n2d,) = r.take("<Q")
        if n2d * 24 > len(data) - r.pos:
            raise InputError(f"Scan {path} declares {n2d:,} 2D points for image {iid} but is too short to hold them.")
        xy_id = np.frombuffer(data, dtype=np.dtype([("xy", "<f8", 2), ("id", "<u8")]), count=n2d, offset=r.pos)
        if n2d and not np.isfinite(xy_id["xy"]).all():
            raise InputError(f"Scan {path} has image {iid} with non-finite 2D points.")
        r.skip(24 * n2d)
        if n2d:
            ids = xy_id["id"]
            refs.update(int(x) for x in np.unique(ids[ids != _INVALID_POINT3D]))
        if iid in imgs:
            raise InputError(f"Scan {path} lists image {iid} twice.")
        imgs[iid] = (cid, n2d)
    return imgs, refs


def _colmap_points_bin(data: bytes, path: Path, imgs: dict[int, tuple[int, int]]) -> set[int]:
    r = _Reader(data, path)
    n = r.count("3D points", 51)
    seen = set()
    for _ in range(n):
        vals = r.take("<Q3d3BdQ")
        pid, xyz, tl = vals[0], vals[1:4], vals[8]
        if not np.isfinite(xyz).all():
            raise InputError(f"Scan {path} has 3D point {pid} with NaN or infinite coordinates.")
        if pid in seen or pid == _INVALID_POINT3D:
            raise InputError(f"Scan {path} has the repeated or invalid 3D point id {pid}.")
        seen.add(pid)
        if tl * 8 > len(data) - r.pos:
            raise InputError(f"Scan {path} declares a track of {tl:,} for 3D point {pid} but is too short.")
        track = np.frombuffer(data, dtype="<u4", count=2 * tl, offset=r.pos).reshape(-1, 2)
        r.skip(8 * tl)
        for iid, idx in track:
            info = imgs.get(int(iid))
            if info is None or int(idx) >= info[1]:
                raise InputError(f"Scan {path} has 3D point {pid} observed in a missing image or 2D point.")
    return seen


def _txt_rows(data: bytes, path: Path) -> list[list[str]]:
    if not is_text(data):
        raise InputError(f"Scan {path} is not a text COLMAP file (it holds binary data).")
    return [ln.split() for ln in data.decode("latin-1").splitlines() if ln.strip() and not ln.lstrip().startswith("#")]


def _colmap_cameras_txt(data: bytes, path: Path) -> dict[int, int]:
    import pycolmap

    counts = _camera_param_counts()
    names = {k: int(v) for k, v in pycolmap.CameraModelId.__members__.items()}
    cams = {}
    for row in _txt_rows(data, path):
        try:
            cid, model, w, h = int(row[0]), names.get(row[1], -1), int(row[2]), int(row[3])
            params = [float(x) for x in row[4:]]
        except (ValueError, IndexError):
            raise InputError(f"Scan {path} has a malformed camera line.") from None
        if model not in counts or len(params) != counts[model]:
            raise InputError(f"Scan {path} has camera {cid} with an unknown model or wrong parameter count.")
        _add_camera(cams, cid, model, w, h, params, path)
    return cams


def _colmap_images_txt(data: bytes, path: Path) -> tuple[dict[int, tuple[int, int]], set[int]]:
    if not is_text(data):
        raise InputError(f"Scan {path} is not a text COLMAP file (it holds binary data).")
    lines = [ln for ln in data.decode("latin-1").splitlines() if not ln.lstrip().startswith("#")]
    while lines and not lines[-1].strip():
        lines.pop()
    # two lines per image; the second (points) may be empty
    i = 0
    while i < len(lines) and not lines[i].strip():
        i += 1
    imgs: dict[int, tuple[int, int]] = {}
    refs: set[int] = set()
    while i < len(lines):
        head = lines[i].split()
        pts = lines[i + 1].split() if i + 1 < len(lines) else []
        i += 2
        try:
            iid = int(head[0])
            pose = [float(x) for x in head[1:8]]
            cid = int(head[8])
            if len(head) < 10 or len(pose) != 7:
                raise IndexError
            vals = [float(x) for x in pts]
        except (ValueError, IndexError):
            raise InputError(f"Scan {path} has a malformed image entry.") from None
        if len(vals) % 3 or not np.isfinite(pose).all() or not np.isfinite(vals).all():
            raise InputError(f"Scan {path} has image {iid} with malformed or non-finite data.")
        if iid in imgs:
            raise InputError(f"Scan {path} lists image {iid} twice.")
        imgs[iid] = (cid, len(vals) // 3)
        for pid3 in vals[2::3]:
            if pid3 != -1:
                if pid3 != int(pid3) or pid3 < 0:
                    raise InputError(f"Scan {path} has image {iid} with a bad 3D point id.")
                refs.add(int(pid3))
    return imgs, refs


def _colmap_points_txt(data: bytes, path: Path, imgs: dict[int, tuple[int, int]]) -> set[int]:
    seen: set[int] = set()
    for row in _txt_rows(data, path):
        try:
            pid = int(row[0])
            xyz = [float(x) for x in row[1:4]]
            rgb = [int(x) for x in row[4:7]]
            float(row[7])
            track = [int(x) for x in row[8:]]
        except (ValueError, IndexError):
            raise InputError(f"Scan {path} has a malformed 3D point line.") from None
        if not np.isfinite(xyz).all():
            raise InputError(f"Scan {path} has 3D point {pid} with NaN or infinite coordinates.")
        if any(not 0 <= c <= 255 for c in rgb) or len(track) % 2 or pid in seen or pid < 0:
            raise InputError(f"Scan {path} has a malformed 3D point {pid}.")
        seen.add(pid)
        for iid, idx in zip(track[::2], track[1::2]):
            info = imgs.get(iid)
            if info is None or not 0 <= idx < info[1]:
                raise InputError(f"Scan {path} has 3D point {pid} observed in a missing image or 2D point.")
    return seen
