"""SMPL / SMPL-X adapter for model files the user supplies (they are licensed; none ship here).

Files: a ``.npz`` with SMPL's arrays (v_template, f, shapedirs, posedirs, J_regressor, weights,
kintree_table), read with ``np.load(allow_pickle=False)``. The ``.pkl`` files of the SMPL website are
pickles; ``convert_pkl_to_npz`` (``deepcloth body convert``) turns the user's own file into an ``.npz``
once, through a restricted unpickler (numpy arrays, scipy.sparse matrices and chumpy arrays read as
plain data, nothing else). The UV atlas is not part of the model files: pass a UV file (an ``.npz``
with ``vt`` (N, 2) and ``ft`` (F, 3), or an ``.obj`` with ``vt`` and ``f v/vt`` records).

Frame: SMPL files are Y up, facing +Z, meters. The adapter works in deepcloth's frame (Z up, facing
-Y; the person's left stays at +X): p_deepcloth = C @ p_smpl with C = [[1,0,0],[0,0,-1],[0,1,0]].
SMPL's zero pose is its T-pose. ``pose`` (J, 3) axis-angles are SMPL's, rotated into deepcloth's axes
(rotvec_deepcloth = C @ rotvec_smpl), i.e. the same convention as the Anny adapter: relative to the
T-pose, in world axes carried by the parent bone. ``translation`` is the world position of the root
(pelvis) joint; ``tpose_vertices`` have the pelvis at the origin. Pose-corrective blend shapes are
applied when ``pose_correctives`` is true (SMPL's own model); ``BodyOutput.skinning`` then moves
T-pose points by linear blend skinning only (exact for the body when pose_correctives is false).
"""

from __future__ import annotations

import io
import pickle
import zipfile
from pathlib import Path

import numpy as np

from deepcloth.body.base import REGIONS, BodyOutput, regions_from_weights, rotvec_to_rotmat_torch
from deepcloth.errors import InputError, ModelError
from deepcloth.extras import require
from deepcloth.geometry import vertex_normals

SMPL_TO_DEEPCLOTH = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
"""C: SMPL's Y-up, +Z-facing frame → deepcloth's Z-up, -Y-facing frame."""

REQUIRED_KEYS = ("v_template", "f", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table")

_BODY22 = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
)
_HAND15 = tuple(f"{f}{k}" for f in ("index", "middle", "pinky", "ring", "thumb") for k in (1, 2, 3))
JOINT_NAMES = {
    24: _BODY22 + ("left_hand", "right_hand"),
    52: _BODY22 + tuple("left_" + n for n in _HAND15) + tuple("right_" + n for n in _HAND15),
    55: _BODY22
    + ("jaw", "left_eye", "right_eye")
    + tuple("left_" + n for n in _HAND15)
    + tuple("right_" + n for n in _HAND15),
}
"""Bone (joint) names of SMPL (24), SMPL-H (52) and SMPL-X (55), in file order."""

_SEMANTIC = dict(
    pelvis="pelvis",
    spine="spine2",
    neck="neck",
    head="head",
    l_shoulder="left_shoulder",
    r_shoulder="right_shoulder",
    l_elbow="left_elbow",
    r_elbow="right_elbow",
    l_wrist="left_wrist",
    r_wrist="right_wrist",
    l_hip="left_hip",
    r_hip="right_hip",
    l_knee="left_knee",
    r_knee="right_knee",
    l_ankle="left_ankle",
    r_ankle="right_ankle",
)


def joint_region(name: str) -> int:
    """Index into ``REGIONS`` of an SMPL joint's bone (the joint rotates the segment below it)."""
    n = name.replace("left_", "").replace("right_", "")
    if n in ("hip",):
        region = "thigh"
    elif n == "knee":
        region = "shin"
    elif n in ("ankle", "foot"):
        region = "foot"
    elif n == "shoulder":
        region = "upper_arm"
    elif n == "elbow":
        region = "forearm"
    elif n in ("wrist", "hand") or n in _HAND15:
        region = "hand"
    elif n in ("neck", "head", "jaw", "eye"):
        region = "head_neck"
    else:
        region = "torso"
    return REGIONS.index(region)


# --- reading files -----------------------------------------------------------------------------------


def _needs_pickle(err: Exception) -> bool:
    return "pickle" in str(err).lower() or "object arrays" in str(err).lower()


def load_model_arrays(path: Path) -> dict[str, np.ndarray]:
    """The SMPL arrays of a ``.npz`` model file, read without pickle (InputError when unusable)."""
    path = Path(path)
    if path.suffix.lower() == ".pkl":
        raise InputError(
            f"{path.name} is a pickle; convert your model file once with "
            f"`deepcloth body convert {path} {path.with_suffix('.npz')}` and pass the .npz."
        )
    try:
        npz = np.load(path, allow_pickle=False)
    except ValueError as err:
        if _needs_pickle(err):
            raise InputError(
                f"{path.name} holds pickled data; convert it with `deepcloth body convert` to a plain .npz."
            ) from err
        raise InputError(f"{path.name} is not a readable .npz model file: {err}.") from err
    except (OSError, zipfile.BadZipFile, EOFError) as err:
        raise InputError(f"{path.name} is not a readable .npz model file: {err}.") from err
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise InputError(f"{path.name} is a single array, not an SMPL .npz model file.")
    with npz:
        missing = [k for k in REQUIRED_KEYS if k not in npz.files]
        if missing:
            raise InputError(f"{path.name} lacks the SMPL arrays {', '.join(missing)}.")
        arrays = {}
        for k in REQUIRED_KEYS:
            try:
                arrays[k] = np.asarray(npz[k])
            except ValueError as err:
                if _needs_pickle(err):
                    raise InputError(
                        f"{path.name} stores {k!r} as a pickled object; convert the file with "
                        "`deepcloth body convert` to a plain .npz."
                    ) from err
                raise InputError(f"{path.name}: cannot read {k!r}: {err}.") from err
    return arrays


def load_uv_file(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vt (N, 2), ft (F, 3)) from an ``.npz`` (keys vt, ft) or an ``.obj`` (vt and f v/vt records)."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        try:
            with np.load(path, allow_pickle=False) as npz:
                vt, ft = np.asarray(npz["vt"], dtype=np.float64), np.asarray(npz["ft"], dtype=np.int64)
        except (KeyError, ValueError, OSError, zipfile.BadZipFile) as err:
            raise InputError(f"{path.name} is not a UV file with arrays 'vt' and 'ft': {err}.") from err
    elif path.suffix.lower() == ".obj":
        vt_list, ft_list = [], []
        try:
            text = path.read_text(encoding="utf-8", errors="replace")
        except OSError as err:
            raise InputError(f"Cannot read the UV file {path.name}: {err}.") from err
        for line in text.splitlines():
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "vt" and len(parts) >= 3:
                vt_list.append((float(parts[1]), float(parts[2])))
            elif parts[0] == "f":
                corners = parts[1:]
                if len(corners) != 3 or any(c.count("/") < 1 or not c.split("/")[1] for c in corners):
                    raise InputError(f"{path.name}: every face must be a triangle with UV indices (f v/vt).")
                ft_list.append([int(c.split("/")[1]) - 1 for c in corners])
        vt, ft = np.array(vt_list, dtype=np.float64).reshape(-1, 2), np.array(ft_list, dtype=np.int64).reshape(-1, 3)
    else:
        raise InputError(f"UV file {path.name} must be an .npz (vt, ft) or an .obj.")
    if vt.ndim != 2 or vt.shape[1] != 2 or ft.ndim != 2 or ft.shape[1] != 3 or len(ft) == 0:
        raise InputError(f"{path.name}: expected vt (N, 2) and ft (F, 3).")
    if ft.min() < 0 or ft.max() >= len(vt) or not np.isfinite(vt).all():
        raise InputError(f"{path.name}: UV face indices out of range or non-finite UVs.")
    return vt, ft


# --- converter (the only place pickle is used: the user's own licensed file) ---------------------------


class _PlainChumpy:
    """Stand-in for a pickled chumpy array: keeps its state, whose ``x`` is the numpy value."""

    def __setstate__(self, state):
        self.__dict__.update(state if isinstance(state, dict) else {"x": state})

    def value(self):
        for key in ("x", "r", "a"):
            if key in self.__dict__ and isinstance(self.__dict__[key], np.ndarray):
                return self.__dict__[key]
        raise InputError("A chumpy object in the pickle carries no array; the file is not an SMPL model.")


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that only builds numpy arrays, scipy.sparse matrices and chumpy stand-ins."""

    _NUMPY = {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
    }

    def find_class(self, module, name):
        if (module, name) in self._NUMPY:
            import importlib

            return getattr(importlib.import_module(module), name)
        if module in ("copy_reg", "copyreg") and name == "_reconstructor":
            import copyreg

            return copyreg._reconstructor
        if module in ("__builtin__", "builtins") and name == "object":
            return object
        if module == "_codecs" and name == "encode":  # bytes in protocol-2 pickles written by Python 3
            import codecs

            return codecs.encode
        if module.startswith("scipy.sparse") and name in ("csc_matrix", "csr_matrix", "coo_matrix"):
            import scipy.sparse

            return getattr(scipy.sparse, name)
        if module.split(".")[0] == "chumpy":
            return _PlainChumpy
        raise InputError(f"The pickle asks for {module}.{name}, which an SMPL model file never contains; refusing it.")


def _plain(value):
    if isinstance(value, _PlainChumpy):
        return np.asarray(value.value())
    if hasattr(value, "toarray"):  # scipy.sparse
        return np.asarray(value.toarray())
    return value


def convert_pkl_to_npz(src: str | Path, dst: str | Path) -> Path:
    """Convert the user's own licensed SMPL / SMPL-X ``.pkl`` into a pickle-free ``.npz`` (the arrays
    deepcloth reads plus any other plain numeric arrays). Only for a file you obtained yourself from
    the model's website: it is read with a restricted unpickler (numpy, scipy.sparse, chumpy data)."""
    src, dst = Path(src), Path(dst)
    try:
        raw = src.read_bytes()
    except OSError as err:
        raise InputError(f"Cannot read {src}: {err}.") from err
    try:
        data = _RestrictedUnpickler(io.BytesIO(raw), encoding="latin1").load()
    except InputError:
        raise
    except Exception as err:
        raise InputError(f"{src.name} is not a readable SMPL pickle: {err}.") from err
    if not isinstance(data, dict):
        raise InputError(f"{src.name} does not hold a dictionary of SMPL arrays.")
    out = {}
    for k, v in data.items():
        v = _plain(v)
        if isinstance(v, np.ndarray) and v.dtype != object:
            out[str(k)] = v
    missing = [k for k in REQUIRED_KEYS if k not in out]
    if missing:
        raise InputError(f"{src.name} lacks the SMPL arrays {', '.join(missing)}.")
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp.npz")
    np.savez(tmp, **out)
    tmp.replace(dst)
    return dst


# --- the adapter ---------------------------------------------------------------------------------------


class SMPLBody:
    """SMPL / SMPL-H / SMPL-X body behind the ``BodyModel`` protocol (forward through smplx's lbs)."""

    def __init__(
        self,
        path: str | Path,
        kind: str = "smpl",
        uv_path: str | Path | None = None,
        num_betas: int = 10,
        gender: str = "neutral",
        pose_correctives: bool = True,
    ):
        import torch

        self.name = kind
        self.gender = gender
        self.pose_correctives = bool(pose_correctives)
        a = load_model_arrays(Path(path))
        try:
            v = np.asarray(a["v_template"], dtype=np.float64)
            f = np.asarray(a["f"], dtype=np.int64)
            sd = np.asarray(a["shapedirs"], dtype=np.float64)
            pd = np.asarray(a["posedirs"], dtype=np.float64)
            jr = np.asarray(a["J_regressor"], dtype=np.float64)
            w = np.asarray(a["weights"], dtype=np.float64)
            kt = np.asarray(a["kintree_table"]).astype(np.int64)
        except (TypeError, ValueError) as err:
            raise InputError(f"{Path(path).name}: an SMPL array has a non-numeric type: {err}.") from err
        n_v, n_j = len(v), w.shape[1] if w.ndim == 2 else -1
        ok = (
            v.ndim == 2
            and v.shape[1] == 3
            and f.ndim == 2
            and f.shape[1] == 3
            and f.min() >= 0
            and f.max() < n_v
            and sd.ndim == 3
            and sd.shape[:2] == (n_v, 3)
            and pd.shape[:2] == (n_v, 3)
            and pd.shape[2] == 9 * (n_j - 1)
            and jr.shape == (n_j, n_v)
            and w.shape == (n_v, n_j)
            and kt.shape == (2, n_j)
        )
        if not ok:
            raise InputError(f"{Path(path).name}: the SMPL arrays have inconsistent shapes.")
        if not all(np.isfinite(x).all() for x in (v, sd, pd, jr, w)):
            raise InputError(f"{Path(path).name}: the SMPL arrays contain NaN or Inf.")
        if n_j not in JOINT_NAMES:
            raise ModelError(
                f"{Path(path).name} has {n_j} joints; deepcloth knows SMPL (24), SMPL-H (52), SMPL-X (55)."
            )
        parents = kt[0].copy()
        parents[0] = -1
        if np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, n_j)):
            raise InputError(f"{Path(path).name}: the kinematic tree must list parents before children.")
        n_shape = sd.shape[2]
        if n_j == 55 and n_shape == 400:  # SMPL-X: 300 shape then 100 expression components
            n_shape = 300
        if int(num_betas) < 1:
            raise ModelError(f"num_betas must be at least 1, got {num_betas}.")
        self.num_betas = min(int(num_betas), n_shape)
        self.shape_size = self.num_betas
        self.bone_names = list(JOINT_NAMES[n_j])
        self.bone_parents = parents
        self.faces = f
        self.skin_weights = w / w.sum(1, keepdims=True)
        self.bone_regions = np.array([joint_region(n) for n in self.bone_names], dtype=np.int64)
        self.regions = regions_from_weights(self.skin_weights, self.bone_regions)
        self._semantic = {k: self.bone_names.index(n) for k, n in _SEMANTIC.items()}
        t = lambda x: torch.from_numpy(np.ascontiguousarray(x))  # noqa: E731
        self._v = t(v)
        self._sd = t(sd[:, :, : self.num_betas])
        self._pd = t(pd.reshape(n_v * 3, -1).T)  # smplx layout: (P, V * 3)
        self._jr = t(jr)
        self._w = t(self.skin_weights)
        self._parents = torch.from_numpy(parents)
        self._c = t(SMPL_TO_DEEPCLOTH)
        self._uv = None
        if uv_path is not None:
            vt, ft = load_uv_file(Path(uv_path))
            if len(ft) != len(f):
                raise InputError(f"The UV file has {len(ft)} faces but the {kind} model has {len(f)}.")
            self._uv = vt[ft]

    # --- static data ---------------------------------------------------------------------------------

    @property
    def face_uvs(self) -> np.ndarray:
        if self._uv is None:
            raise ModelError(
                f"The {self.name} model file has no UV atlas; pass a UV file with --body-uv PATH (body.uv_path)."
            )
        return self._uv

    def bone_index(self, name: str) -> int:
        try:
            return self.bone_names.index(name)
        except ValueError:
            raise ModelError(f"The {self.name} skeleton has no joint named {name!r}.") from None

    def semantic_joints(self) -> dict[str, int]:
        return dict(self._semantic)

    def default_shape(self) -> np.ndarray:
        return np.zeros(self.shape_size)

    def shape_from_dict(self, values: dict[str, float]) -> np.ndarray:
        """Betas from {"beta0": .., "beta1": ..} (missing ones 0)."""
        from deepcloth.errors import ConfigError

        shape = self.default_shape()
        for k, val in values.items():
            if not (k.startswith("beta") and k[4:].isdigit() and int(k[4:]) < self.shape_size):
                raise ConfigError(f"Unknown {self.name} shape value {k!r}; use beta0..beta{self.shape_size - 1}.")
            shape[int(k[4:])] = float(val)
        return shape

    # --- torch core ------------------------------------------------------------------------------------

    def _betas(self, shape):
        import torch

        s = (
            torch.zeros(1, self.shape_size, dtype=torch.float64)
            if shape is None
            else torch.as_tensor(shape, dtype=torch.float64)
        )
        if s.dim() == 1:
            s = s[None]
        if s.shape[-1] != self.shape_size:
            raise ModelError(f"A {self.name} shape vector has {self.shape_size} betas, got {s.shape[-1]}.")
        return s

    def forward_torch(self, pose=None, shape=None, translation=None) -> dict:
        """Differentiable forward pass (see the module docstring for frames); torch tensors out:
        vertices (B, V, 3), joints (B, J, 3), bone_transforms, skinning (B, J, 4, 4), tpose_vertices."""
        import torch

        lbs = require("smplx.lbs")
        batch_rigid_transform, blend_shapes, vertices2joints = (
            lbs.batch_rigid_transform,
            lbs.blend_shapes,
            lbs.vertices2joints,
        )

        n_j = len(self.bone_names)
        betas = self._betas(shape)
        pose = (
            torch.zeros(1, n_j, 3, dtype=torch.float64) if pose is None else torch.as_tensor(pose, dtype=torch.float64)
        )
        if pose.dim() == 2:
            pose = pose[None]
        if pose.shape[-2:] != (n_j, 3):
            raise ModelError(f"A {self.name} pose has shape (T, {n_j}, 3), got {tuple(pose.shape)}.")
        b = max(pose.shape[0], betas.shape[0])
        trans = (
            torch.zeros(1, 3, dtype=torch.float64)
            if translation is None
            else torch.as_tensor(translation, dtype=torch.float64)
        )
        trans = trans.reshape(-1, 3).expand(b, 3)
        c = self._c
        v_shaped = self._v + blend_shapes(betas, self._sd)  # (B', V, 3), SMPL frame
        joints = vertices2joints(self._jr, v_shaped)
        rot = rotvec_to_rotmat_torch(pose @ c)  # rotvec_smpl = C^T rotvec, row-vector form
        rot = rot.expand(b, n_j, 3, 3)
        v_shaped_b = v_shaped.expand(b, -1, -1)
        joints_b = joints.expand(b, -1, -1)
        v_posed = v_shaped_b
        if self.pose_correctives:
            eye = torch.eye(3, dtype=torch.float64)
            feat = (rot[:, 1:] - eye).reshape(b, -1)
            v_posed = v_shaped_b + (feat @ self._pd).reshape(b, -1, 3)
        posed_joints, rel = batch_rigid_transform(rot, joints_b, self._parents, dtype=torch.float64)
        blended = torch.einsum("vj,bjk->bvk", self._w, rel.reshape(b, n_j, 16)).reshape(b, -1, 4, 4)
        verts = (blended[..., :3, :3] @ v_posed[..., None])[..., 0] + blended[..., :3, 3]
        root = joints[:, :1]  # (B', 1, 3) pelvis at rest
        offset = (trans @ c)[:, None] - root.expand(b, 1, 3)  # SMPL-frame shift putting the pelvis at trans
        to_dc = lambda x: x @ c.T  # noqa: E731  (row vectors: p_dc = C p_smpl)
        verts_dc = to_dc(verts + offset)
        joints_dc = to_dc(posed_joints + offset)
        g = c @ rel[..., :3, :3] @ c.T  # world rotations relative to the T-pose, deepcloth frame
        tpose_joints = to_dc(joints_b - root.expand(b, 1, 3))
        skin_t = joints_dc - (g @ tpose_joints[..., None])[..., 0]
        return dict(
            vertices=verts_dc,
            joints=joints_dc,
            bone_transforms=_homogeneous(g, joints_dc),
            skinning=_homogeneous(g, skin_t),
            tpose_vertices=to_dc(v_shaped - root),
            tpose_joints=to_dc(joints - root),
        )

    # --- numpy API ---------------------------------------------------------------------------------------

    def tpose_vertices(self, shape: np.ndarray | None = None) -> np.ndarray:
        import torch

        with torch.no_grad():
            return self.forward_torch(None, shape)["tpose_vertices"][0].numpy().copy()

    rest_vertices = tpose_vertices
    """SMPL's rest pose is its T-pose."""

    def tpose_joints(self, shape: np.ndarray | None = None) -> np.ndarray:
        import torch

        with torch.no_grad():
            return self.forward_torch(None, shape)["tpose_joints"][0].numpy().copy()

    def forward(self, pose=None, shape=None, translation=None) -> BodyOutput:
        import torch

        single = pose is None or np.ndim(pose) == 2
        if pose is not None and np.asarray(pose).shape[-2:] != (len(self.bone_names), 3):
            raise ModelError(f"A {self.name} pose has shape ({len(self.bone_names)}, 3) or (T, J, 3).")
        with torch.no_grad():
            out = self.forward_torch(
                None if pose is None else torch.from_numpy(np.array(pose, dtype=np.float64)),
                None if shape is None else np.asarray(shape, dtype=np.float64),
                None if translation is None else torch.from_numpy(np.array(translation, dtype=np.float64)),
            )
        res = {k: out[k].numpy() for k in ("vertices", "bone_transforms", "joints", "skinning")}
        if single and res["vertices"].shape[0] == 1:
            res = {k: v[0] for k, v in res.items()}
        return BodyOutput(**res)

    def vertex_normals(self, vertices: np.ndarray) -> np.ndarray:
        return vertex_normals(vertices, self.faces)


def _homogeneous(rot, trans):
    import torch

    top = torch.cat([rot, trans[..., None]], dim=-1)
    bottom = torch.zeros(rot.shape[:-2] + (1, 4), dtype=rot.dtype)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)
