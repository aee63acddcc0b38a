"""Animated triangle meshes -> one binary glTF 2.0 file (GLB), read back, and checked with the
Khronos glTF validator.

The animation is a point cache in plain glTF: frame 0 is the mesh, frame ``k >= 1`` is morph target
``k - 1`` (``frames[k] - frames[0]``), and one animation drives each node's morph ``weights`` with a
one-hot key at ``t = k / fps``. The keys are LINEAR: between two keys the weights cross-fade, which
is exactly the linear interpolation of the two frames' positions, so a viewer playing faster than
``fps`` shows smooth motion where STEP would hold each frame. Coordinates come in deepcloth's frame
(meters, +Z up, facing -Y) and are written in glTF's (+Y up, facing +Z); Blender's importer turns
them back, so an imported object has the pipeline's coordinates.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pygltflib as gl

from deepcloth.errors import InputError, MissingInputError, StageError, StorageError
from deepcloth.geometry import vertex_normals

_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_UNSIGNED_SHORT, _UNSIGNED_INT, _FLOAT = 5123, 5125, 5126

# deepcloth (x, y, z) -> glTF (x, z, -y): the proper rotation taking +Z up to +Y up (row vectors: p @ _TO_GLTF).
_TO_GLTF = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

_REPO = Path(__file__).resolve().parents[2]
VALIDATOR_SCRIPT = _REPO / "tools" / "gltf_validate.mjs"
"""The node script that prints the validator's report (a source checkout's ``tools/``)."""
VALIDATOR_PACKAGE = _REPO / ".tools" / "node_modules" / "gltf-validator"
"""Where ``scripts/setup.sh`` installs the npm package ``gltf-validator``."""


@dataclass
class AnimatedMesh:
    """One animated triangle mesh: ``frames`` (T, N, 3) positions per frame in deepcloth's frame,
    ``faces`` (F, 3) indices into N, a linear base colour in [0, 1], optional ``uv`` (N, 2) with
    the origin at the bottom left (OBJ / PLY / Blender convention). ``name`` names the node, the
    mesh and the material."""

    name: str
    faces: np.ndarray
    frames: np.ndarray
    color: tuple[float, float, float]
    uv: np.ndarray | None = None


@dataclass
class _Checked:
    name: str
    faces: np.ndarray  # (F, 3) int64
    frames: np.ndarray  # (T, N, 3) float64
    color: tuple[float, float, float]
    uv: np.ndarray | None  # (N, 2) float64


def _check_mesh(mesh: AnimatedMesh, i: int) -> _Checked:
    what = f"animated mesh {i}" + (f" ({mesh.name!r})" if isinstance(mesh.name, str) else "")
    if not isinstance(mesh.name, str) or not mesh.name.strip():
        raise InputError(f"{what} has no name: every mesh needs a non-empty name.")
    frames = np.asarray(mesh.frames)
    if frames.ndim != 3 or frames.shape[2] != 3 or frames.shape[0] < 1 or frames.shape[1] < 3:
        raise InputError(f"{what}: frames must be (T >= 1, N >= 3, 3) positions, got shape {frames.shape}.")
    if not np.issubdtype(frames.dtype, np.number) or np.iscomplexobj(frames):
        raise InputError(f"{what}: frames must be real numbers, got dtype {frames.dtype}.")
    frames = frames.astype(np.float64)
    if not np.isfinite(frames).all() or np.abs(frames).max() > 1e30:
        raise InputError(f"{what}: frames hold NaN, infinite or float32-overflowing positions.")
    n = frames.shape[1]
    faces = np.asarray(mesh.faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0 or not np.issubdtype(faces.dtype, np.integer):
        raise InputError(f"{what}: faces must be a non-empty (F, 3) integer array, got {faces.dtype} {faces.shape}.")
    if faces.min() < 0 or faces.max() >= n:
        raise InputError(f"{what}: faces index vertices {faces.min()}..{faces.max()}, outside 0..{n - 1}.")
    color = np.asarray(mesh.color, dtype=np.float64) if np.size(mesh.color) == 3 else None
    if color is None or not np.isfinite(color).all() or color.min() < 0.0 or color.max() > 1.0:
        raise InputError(f"{what}: color must be three linear values in [0, 1], got {mesh.color!r}.")
    uv = None
    if mesh.uv is not None:
        uv = np.asarray(mesh.uv, dtype=np.float64)
        if uv.shape != (n, 2) or not np.isfinite(uv).all():
            raise InputError(f"{what}: uv must be ({n}, 2) finite texture coordinates, got shape {uv.shape}.")
    return _Checked(mesh.name, faces.astype(np.int64), frames, tuple(float(c) for c in color), uv)


def _check(meshes: list[AnimatedMesh], fps: float) -> list[_Checked]:
    if not isinstance(meshes, (list, tuple)) or not meshes:
        raise InputError("write_animated_glb needs a non-empty list of AnimatedMesh.")
    if not np.isscalar(fps) or not np.isfinite(fps) or fps <= 0:
        raise InputError(f"fps must be a positive finite number, got {fps!r}.")
    checked = [_check_mesh(m, i) for i, m in enumerate(meshes)]
    names = [c.name for c in checked]
    if len(set(names)) != len(names):
        raise InputError(f"animated mesh names must be unique, got {names}.")
    counts = {c.name: c.frames.shape[0] for c in checked}
    if len(set(counts.values())) != 1:
        raise InputError(f"all meshes of one animation need the same frame count, got {counts}.")
    return checked


class _Buffer:
    """The GLB's one binary buffer: bufferViews appended 4-byte aligned, joined once at the end."""

    def __init__(self, doc: gl.GLTF2):
        self.doc, self.chunks, self.size = doc, [], 0

    def view(self, data: np.ndarray, target: int | None = None, stride: int | None = None) -> int:
        data = np.ascontiguousarray(data)
        pad = -self.size % 4
        if pad:
            self.chunks.append(b"\0" * pad)
            self.size += pad
        self.doc.bufferViews.append(
            gl.BufferView(buffer=0, byteOffset=self.size, byteLength=data.nbytes, byteStride=stride, target=target)
        )
        self.chunks.append(memoryview(data).cast("B"))
        self.size += data.nbytes
        return len(self.doc.bufferViews) - 1

    def accessor(self, view: int, data: np.ndarray, kind: str, *, offset: int = 0, bounds: bool = True) -> int:
        """An accessor over ``data`` (its rows are elements) at ``offset`` bytes into ``view``."""
        ctype = {np.dtype(np.float32): _FLOAT, np.dtype(np.uint32): _UNSIGNED_INT, np.dtype(np.uint16): _UNSIGNED_SHORT}
        flat = data.reshape(len(data), -1)
        self.doc.accessors.append(
            gl.Accessor(
                bufferView=view,
                byteOffset=offset,
                componentType=ctype[data.dtype],
                count=len(data),
                type=kind,
                min=flat.min(axis=0).tolist() if bounds else None,
                max=flat.max(axis=0).tolist() if bounds else None,
            )
        )
        return len(self.doc.accessors) - 1

    def blob(self) -> bytes:
        pad = -self.size % 4
        return b"".join([*self.chunks, b"\0" * pad])


def _add_mesh(doc: gl.GLTF2, buf: _Buffer, m: _Checked, normals: bool, rot: np.ndarray) -> int:
    t, n = m.frames.shape[:2]
    pos = (m.frames @ rot).astype(np.float32)  # (T, N, 3) in glTF's frame
    attrs = gl.Attributes(POSITION=buf.accessor(buf.view(pos[0], _ARRAY_BUFFER), pos[0], gl.VEC3))
    nrm = None
    if normals:
        nrm = (vertex_normals(m.frames, m.faces, default=(0.0, 0.0, 1.0)) @ rot).astype(np.float32)
        attrs.NORMAL = buf.accessor(buf.view(nrm[0], _ARRAY_BUFFER), nrm[0], gl.VEC3, bounds=False)
    if m.uv is not None:
        uv = np.column_stack([m.uv[:, 0], 1.0 - m.uv[:, 1]]).astype(np.float32)  # glTF's origin is the top left
        attrs.TEXCOORD_0 = buf.accessor(buf.view(uv, _ARRAY_BUFFER), uv, gl.VEC2, bounds=False)
    # uint16 while every index fits below 65535 (the spec reserves each type's largest value).
    index_type = np.uint16 if n <= 65535 else np.uint32
    idx = m.faces.astype(index_type).reshape(-1, 1)
    indices = buf.accessor(buf.view(idx, _ELEMENT_ARRAY_BUFFER), idx, gl.SCALAR)

    targets = []
    if t > 1:
        stride = n * 12
        dpos = pos[1:] - pos[0]  # (T-1, N, 3): the rounding error of base + delta stays within a float32 ulp
        view = buf.view(dpos, _ARRAY_BUFFER, stride=12)  # one view, an accessor per frame: a stride is required
        lo, hi = dpos.min(axis=1), dpos.max(axis=1)
        first = len(doc.accessors)
        doc.accessors += [
            gl.Accessor(
                bufferView=view, byteOffset=k * stride, componentType=_FLOAT, count=n, type=gl.VEC3,
                min=lo[k].tolist(), max=hi[k].tolist(),
            )
            for k in range(t - 1)
        ]  # fmt: skip
        targets = [{"POSITION": first + k} for k in range(t - 1)]
        if nrm is not None:
            view = buf.view(nrm[1:] - nrm[0], _ARRAY_BUFFER, stride=12)
            first = len(doc.accessors)
            doc.accessors += [
                gl.Accessor(bufferView=view, byteOffset=k * stride, componentType=_FLOAT, count=n, type=gl.VEC3)
                for k in range(t - 1)
            ]
            for k, target in enumerate(targets):
                target["NORMAL"] = first + k
    prim = gl.Primitive(attributes=attrs, indices=indices, material=len(doc.materials), mode=gl.TRIANGLES)
    prim.targets = [gl.Attributes(**tg) for tg in targets] or None
    names = {"targetNames": [f"frame_{k:04d}" for k in range(1, t)]} if t > 1 else {}
    doc.meshes.append(gl.Mesh(name=m.name, primitives=[prim], weights=[0.0] * (t - 1) or None, extras=names))
    doc.materials.append(
        gl.Material(
            name=m.name,
            pbrMetallicRoughness=gl.PbrMetallicRoughness(
                baseColorFactor=[*m.color, 1.0], metallicFactor=0.0, roughnessFactor=0.9
            ),
            doubleSided=True,  # garments are open surfaces: their inside shows
        )
    )
    doc.nodes.append(gl.Node(name=m.name, mesh=len(doc.meshes) - 1))
    return len(doc.nodes) - 1


def write_animated_glb(
    path, meshes: list[AnimatedMesh], fps: float, *, normals: bool = True, y_up: bool = False
) -> Path:
    """Write ``meshes`` as one GLB: a node, mesh and double-sided PBR material per mesh, frame 0 as
    the geometry and frames 1..T-1 as morph targets named ``frame_0001``... played by one LINEAR
    weights animation at ``fps`` (none when T == 1). With ``normals`` (default) frame 0's vertex
    normals and each frame's normal deltas are written too, so shading follows the motion; without,
    viewers shade flat. Positions are in deepcloth's frame (Z up), turned into glTF's Y up; with
    ``y_up`` they are already in glTF's axes (e.g. a user's Y-up scan frame) and written as they
    are. Bad input raises InputError, a failed write StorageError."""
    checked = _check(meshes, fps)
    rot = np.eye(3) if y_up else _TO_GLTF
    doc = gl.GLTF2(asset=gl.Asset(version="2.0", generator="deepcloth"), scene=0)
    buf = _Buffer(doc)
    nodes = [_add_mesh(doc, buf, m, normals, rot) for m in checked]
    doc.scenes.append(gl.Scene(name="deepcloth", nodes=nodes))
    t = checked[0].frames.shape[0]
    if t > 1:
        times = (np.arange(t) / float(fps)).astype(np.float32).reshape(-1, 1)
        weights = np.zeros((t, t - 1), dtype=np.float32)
        weights[1:] = np.eye(t - 1, dtype=np.float32)  # key k: one-hot on target k-1; key 0: all 0 (the base)
        weights = weights.reshape(-1, 1)
        time_acc = buf.accessor(buf.view(times), times, gl.SCALAR)
        weight_acc = buf.accessor(buf.view(weights), weights, gl.SCALAR, bounds=False)
        samplers = [gl.AnimationSampler(input=time_acc, output=weight_acc, interpolation="LINEAR") for _ in nodes]
        channels = [
            gl.AnimationChannel(sampler=i, target=gl.AnimationChannelTarget(node=node, path="weights"))
            for i, node in enumerate(nodes)
        ]
        doc.animations.append(gl.Animation(name="cloth", samplers=samplers, channels=channels))
    blob = buf.blob()
    doc.buffers.append(gl.Buffer(byteLength=len(blob)))
    doc.set_binary_blob(blob)
    path = Path(path)
    part = path.with_name(path.name + ".part")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        doc.save_binary(str(part))
        os.replace(part, path)
    except OSError as err:
        part.unlink(missing_ok=True)
        raise StorageError(f"cannot write {path}: {err.strerror or err}.") from err
    return path


def _read_accessor(doc: gl.GLTF2, blob: bytes, index: int) -> np.ndarray:
    acc = doc.accessors[index]
    width = {gl.SCALAR: 1, gl.VEC2: 2, gl.VEC3: 3}.get(acc.type)
    dtype = {_FLOAT: "<f4", _UNSIGNED_INT: "<u4", _UNSIGNED_SHORT: "<u2"}.get(acc.componentType)
    view = doc.bufferViews[acc.bufferView] if acc.bufferView is not None else None
    if width is None or dtype is None or view is None or acc.sparse is not None:
        raise InputError(f"accessor {index} is not a plain tightly packed array this reader knows.")
    if view.byteStride not in (None, width * np.dtype(dtype).itemsize):
        raise InputError(f"accessor {index} is interleaved (byteStride {view.byteStride}), not written by deepcloth.")
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    count = acc.count * width
    if start + count * np.dtype(dtype).itemsize > len(blob):
        raise InputError(f"accessor {index} reaches past the end of the binary chunk.")
    return np.frombuffer(blob, dtype=dtype, count=count, offset=start).reshape(acc.count, width)


def read_animated_glb(path, *, y_up: bool = False) -> dict[str, np.ndarray]:
    """Decode a GLB written by :func:`write_animated_glb`: node name -> (T, N, 3) float64 frames in
    deepcloth's frame, each frame rebuilt from the base positions, the morph targets and the
    animation's weights at its keys (T == 1 without animation). A file that is not such a GLB
    raises InputError. ``y_up``: return glTF's own axes (as written with ``y_up``)."""
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"{path} does not exist.")
    try:
        doc = gl.GLTF2().load_binary(str(path))
        blob = doc.binary_blob()
    except Exception as err:  # pygltflib raises anything from struct.error to KeyError on a bad file
        raise InputError(f"{path} is not a readable GLB file ({type(err).__name__}: {err}).") from err
    if doc is None or blob is None:
        raise InputError(f"{path} is not a GLB file with a binary chunk.")
    weights_of = {}
    for anim in doc.animations:
        for ch in anim.channels:
            if ch.target.path == "weights":
                s = anim.samplers[ch.sampler]
                weights_of[ch.target.node] = _read_accessor(doc, blob, s.output).ravel()
    out = {}
    for i, node in enumerate(doc.nodes):
        if node.mesh is None:
            continue
        prim = doc.meshes[node.mesh].primitives[0]
        base = _read_accessor(doc, blob, prim.attributes.POSITION).astype(np.float64)
        targets = [tg["POSITION"] if isinstance(tg, dict) else tg.POSITION for tg in prim.targets or []]
        if i in weights_of and targets:
            deltas = np.stack([_read_accessor(doc, blob, k) for k in targets]).astype(np.float64)
            w = weights_of[i].reshape(-1, len(targets)).astype(np.float64)
            frames = base + np.einsum("tk,knc->tnc", w, deltas)
        else:
            frames = base[None]
        out[node.name or f"node_{i}"] = frames if y_up else frames @ _TO_GLTF.T
    if not out:
        raise InputError(f"{path} has no mesh node.")
    return out


def validate_glb(path, *, timeout: float = 300.0) -> dict:
    """Run the Khronos glTF validator on ``path`` (node + ``tools/gltf_validate.mjs``) and return
    its issue summary: ``numErrors``, ``numWarnings``, ``numInfos``, ``numHints`` and ``messages``
    (each with ``code``, ``message``, ``severity``, ``pointer``). MissingInputError when node or
    the validator is not installed (``bash scripts/setup.sh`` installs it)."""
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"{path} does not exist.")
    node = shutil.which("node")
    if node is None or not VALIDATOR_SCRIPT.is_file() or not (VALIDATOR_PACKAGE / "package.json").is_file():
        raise MissingInputError(
            "the Khronos glTF validator is not installed (needs node and the npm package gltf-validator "
            f"under {VALIDATOR_PACKAGE.parent}): run `bash scripts/setup.sh` in the deepcloth checkout."
        )
    try:
        done = subprocess.run(
            [node, str(VALIDATOR_SCRIPT), str(path)], capture_output=True, text=True, timeout=timeout, check=False
        )
    except subprocess.TimeoutExpired as err:
        raise StageError(f"the glTF validator took more than {timeout:.0f} s on {path}.") from err
    if done.returncode != 0:
        raise StageError(f"the glTF validator failed on {path}: {done.stderr.strip()[-500:]}")
    try:
        issues = json.loads(done.stdout)["issues"]
    except (json.JSONDecodeError, KeyError) as err:
        raise StageError(f"the glTF validator printed no report for {path}.") from err
    keys = ("numErrors", "numWarnings", "numInfos", "numHints", "messages")
    return {k: issues.get(k, [] if k == "messages" else 0) for k in keys}
