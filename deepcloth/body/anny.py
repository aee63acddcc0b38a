"""Anny adapter: the default body model (``anny.Anny()``, ships in the ``anny`` wheel, no network).

Frame: meters, Z up, the body faces -Y, the person's left side at +X (Anny's own frame).

Poses. Anny rests in an A-pose (``rest_vertices``). deepcloth's garment space is T-posed, so the
adapter builds, for every shape, a T-pose from the rest pose (``tpose_vertices``): upper arms, forearms
and hands horizontal along ±X (palms down), thighs in the frontal plane, knees straight, feet kept as
at rest; the root bone's head sits at the origin. ``pose`` is a (J, 3) axis-angle per bone relative
to that T-pose, in the SMPL convention: with G_c the world rotation of bone c relative to the T-pose,
``G_c = G_parent(c) @ rotvec_to_rotmat(pose[c])`` and ``G_root = rotvec_to_rotmat(pose[0])``, so each
axis-angle is expressed in the world axes of the T-pose as carried by the parent bone (the root's in
world axes); each bone rotates about its own head. ``translation`` is the world position of the root
bone's head. ``forward(zeros)`` is the T-pose. The posed vertices are the linear-blend skinning of the
T-pose vertices by ``BodyOutput.skinning`` (posed bone world @ inverse T-pose bone world), so points
attached to the T-pose body (garments) move exactly like the body (``skin_points``).

With ``tpose=False`` the zero pose is Anny's own rest pose instead (root head moved to the origin), and
``forward`` then equals Anny's own forward pass (its "local-ref" pose parameters, see
``anny_pose_parameters`` / ``pose_from_anny``).
"""

from __future__ import annotations

import re
import threading
from functools import lru_cache

import numpy as np

from deepcloth.body.base import (
    REGIONS,
    SEMANTIC_JOINTS,
    BodyOutput,
    KinematicTree,
    lbs_premultiply,
    lbs_torch,
    regions_from_weights,
    rotmat_to_rotvec,
    rotvec_to_rotmat_torch,
)
from deepcloth.errors import ConfigError, ModelError
from deepcloth.geometry import vertex_normals

RIGS = ("default", "cmu_mb")
"""Rigs the adapter knows (T-pose recipe, semantic joints, CMU bone table): Anny's own rig (``default``,
the one rig deepcloth fits, animates and trains on: ``deepcloth.body.RIG``) and the CMU-named one."""

# Per rig: bone names of the semantic joints, the arm/leg chains for the T-pose and the hand's
# across-knuckles pair (index → little finger), '{s}' being the side suffix.
_RIG_TABLES = {
    "default": dict(
        side=lambda s: f".{s}",
        semantic=dict(
            pelvis="root",
            spine="spine03",
            neck="neck01",
            head="head",
            shoulder="upperarm01{s}",
            elbow="lowerarm01{s}",
            wrist="wrist{s}",
            hip="upperleg01{s}",
            knee="lowerleg01{s}",
            ankle="foot{s}",
        ),
        hand_tip="finger3-1{s}",
        knuckles=("finger2-1{s}", "finger5-1{s}"),
        # CMU bone name → the bones of this rig that play it (motions are written in CMU names;
        # Anny's twist bones, extra spine and neck bones and fingers follow their parents)
        cmu={
            "Hips": ("root",),
            "LowerBack": ("spine05",),
            "Spine": ("spine03",),
            "Spine1": ("spine01",),
            "Neck": ("neck01",),
            "Neck1": ("neck02",),
            "Head": ("head",),
            "{c}HipJoint": ("pelvis{s}",),
            "{S}UpLeg": ("upperleg01{s}",),
            "{S}Leg": ("lowerleg01{s}",),
            "{S}Foot": ("foot{s}",),
            "{S}ToeBase": tuple(f"toe{k}-1{{s}}" for k in (3, 1, 2, 4, 5)),  # the middle toe aims the foot
            "{S}Shoulder": ("clavicle{s}",),
            "{S}Arm": ("upperarm01{s}",),
            "{S}ForeArm": ("lowerarm01{s}",),
            "{S}Hand": ("wrist{s}",),
        },
    ),
    "cmu_mb": dict(
        side=lambda s: "Left" if s == "L" else "Right",
        semantic=dict(
            pelvis="Hips",
            spine="Spine",
            neck="Neck",
            head="Head",
            shoulder="{s}Arm",
            elbow="{s}ForeArm",
            wrist="{s}Hand",
            hip="{s}UpLeg",
            knee="{s}Leg",
            ankle="{s}Foot",
        ),
        hand_tip="{s}HandFinger1",
        knuckles=None,
        cmu=None,  # the rig's own names are CMU names
    ),
}

_REGION_PATTERNS = (  # first match wins; anything else is torso
    ("hand", r"wrist|finger|metacarpal|thumb|hand"),
    ("forearm", r"lowerarm|forearm"),
    ("upper_arm", r"upperarm|arm"),
    ("foot", r"foot|toe"),
    ("shin", r"lowerleg|^(left|right)leg$|shin|calf"),
    ("thigh", r"upperleg|upleg|thigh"),
    ("head_neck", r"neck|head|eye|jaw|tongue|ear"),
)


def bone_region(name: str) -> int:
    """Index into ``REGIONS`` of the body region a bone (by its name) belongs to."""
    low = name.lower()
    for region, pattern in _REGION_PATTERNS:
        if re.search(pattern, low):
            return REGIONS.index(region)
    return REGIONS.index("torso")


_LOAD_LOCK = threading.Lock()


@lru_cache(maxsize=4)
def _load_anny(rig: str):
    """Load ``anny.Anny`` once per process and rig."""
    from deepcloth._warp import quiet_warp

    quiet_warp()
    try:
        import anny
    except ImportError as err:  # pragma: no cover - the wheel is a dependency
        raise ModelError("The anny package is not installed; install it with `pip install anny`.") from err
    with _LOAD_LOCK:
        try:
            return anny.Anny(rig="anny" if rig == "default" else rig)
        except Exception as err:
            raise ModelError(f"Cannot load the Anny body model with rig {rig!r}: {err}.") from err


class AnnyBody:
    """The Anny body model behind the ``BodyModel`` protocol (float64 numpy outside, torch inside)."""

    name = "anny"

    def __init__(self, rig: str = "default", tpose: bool = True, gender: float = 0.5):
        if rig not in RIGS:
            raise ConfigError(f"Unknown Anny rig {rig!r}; choose one of {', '.join(RIGS)}.")
        import torch

        self.rig = rig
        self.tpose = bool(tpose)
        self._gender = float(gender)
        m = _load_anny(rig)
        self._model = m
        self._dtype = torch.float64
        self.bone_names: list[str] = list(m.bone_labels)
        self.bone_parents = np.asarray(m.bone_parents, dtype=np.int64)
        self.shape_labels: list[str] = list(m.phenotype_labels)
        self.shape_size = len(self.shape_labels)
        faces = m.faces.detach().cpu().numpy().astype(np.int64)
        if faces.ndim != 2 or faces.shape[1] != 3:
            faces = np.asarray(m.get_triangular_faces().cpu().numpy(), dtype=np.int64)
            uv_faces = None
        else:
            uv_faces = m.face_texture_coordinate_indices.detach().cpu().numpy().astype(np.int64)
        self.faces = faces
        self._uv = m.texture_coordinates.detach().cpu().numpy().astype(np.float64)
        self._uv_faces = uv_faces
        self.base_mesh_vertex_indices = m.base_mesh_vertex_indices.detach().cpu().numpy().astype(np.int64)
        """(V,) index of each Anny vertex in the MakeHuman hm08 base mesh."""

        idx = m.vertex_bone_indices.detach().cpu().numpy().astype(np.int64)
        w = m.vertex_bone_weights.detach().cpu().numpy().astype(np.float64)
        n_v, n_j = idx.shape[0], len(self.bone_names)
        dense = np.zeros((n_v, n_j))
        np.add.at(dense, (np.repeat(np.arange(n_v), idx.shape[1]), idx.ravel()), w.ravel())
        self.skin_weights = dense
        self._w_torch = torch.from_numpy(dense)
        self._tree = KinematicTree(self.bone_parents)
        self.bone_regions = np.array([bone_region(n) for n in self.bone_names], dtype=np.int64)
        """(J,) index into ``REGIONS`` of each bone."""
        self.regions = regions_from_weights(dense, self.bone_regions)
        self._table = _RIG_TABLES[rig]
        self._semantic = self._semantic_table()
        self._tpose_cache: dict[bytes, dict] = {}

    # --- static data -----------------------------------------------------------------------------

    @property
    def face_uvs(self) -> np.ndarray:
        """(F, 3, 2) per-face-corner UVs of Anny's (MakeHuman) atlas."""
        if self._uv_faces is None:
            raise ModelError("This Anny topology has no UV atlas matching its triangles.")
        return self._uv[self._uv_faces]

    @property
    def num_vertices(self) -> int:
        return self.skin_weights.shape[0]

    def bone_index(self, name: str) -> int:
        """Index of a bone by its name (ModelError if the rig has no such bone)."""
        try:
            return self.bone_names.index(name)
        except ValueError:
            raise ModelError(f"The Anny {self.rig} rig has no bone named {name!r}.") from None

    @property
    def cmu_bones(self) -> dict[str, tuple[int, ...]]:
        """CMU bone name (``Hips``, ``LeftArm``, ...) → indices of the bones of this rig that play it
        (retargeting and the built-in motions are written in CMU names)."""
        table = self._table["cmu"]
        if table is None:
            return {n: (i,) for i, n in enumerate(self.bone_names)}
        out = {}
        for key, bones in table.items():  # {S}: Left / Right, {c}: L / R in the CMU name
            sided = "{S}" in key or "{c}" in key
            for side, big in (("L", "Left"), ("R", "Right")) if sided else ((None, None),):
                name = key.replace("{S}", big).replace("{c}", side) if side else key
                out[name] = tuple(self.bone_index(b.format(s=self._table["side"](side)) if side else b) for b in bones)
        return out

    def _side_name(self, template: str, side: str) -> str:
        return template.format(s=self._table["side"](side))

    def _semantic_table(self) -> dict[str, int]:
        out = {}
        for key in SEMANTIC_JOINTS:
            if key[:2] in ("l_", "r_"):
                side = "L" if key[0] == "l" else "R"
                name = self._side_name(self._table["semantic"][key[2:]], side)
            else:
                name = self._table["semantic"][key]
            out[key] = self.bone_index(name)
        return out

    def semantic_joints(self) -> dict[str, int]:
        """Bone index of each semantic joint (``SEMANTIC_JOINTS``)."""
        return dict(self._semantic)

    def default_shape(self) -> np.ndarray:
        """All phenotype values at 0.5 (Anny's neutral) but the gender chosen at construction
        (0 male, 1 female)."""
        shape = np.full(self.shape_size, 0.5)
        if "gender" in self.shape_labels:
            shape[self.shape_labels.index("gender")] = self._gender
        return shape

    def shape_from_dict(self, values: dict[str, float]) -> np.ndarray:
        """Shape vector from phenotype values by name (gender, age, muscle, weight, height,
        proportions, each in [0, 1]; missing ones stay at 0.5)."""
        unknown = set(values) - set(self.shape_labels)
        if unknown:
            raise ConfigError(f"Unknown Anny shape value(s) {sorted(unknown)}; known: {', '.join(self.shape_labels)}.")
        shape = np.full(self.shape_size, 0.5)
        for k, v in values.items():
            shape[self.shape_labels.index(k)] = float(v)
        return shape

    def shape_to_dict(self, shape: np.ndarray) -> dict[str, float]:
        return {k: float(v) for k, v in zip(self.shape_labels, np.asarray(shape, dtype=np.float64))}

    # --- torch core --------------------------------------------------------------------------------

    def _shape_tensor(self, shape):
        import torch

        if shape is None:
            shape = self.default_shape()
        s = torch.as_tensor(shape, dtype=self._dtype)
        if s.dim() == 1:
            s = s[None]
        if s.shape[-1] != self.shape_size:
            raise ModelError(f"An Anny shape vector has {self.shape_size} values, got {s.shape[-1]}.")
        return s

    def rest_model_torch(self, shape) -> dict:
        """Anny's rest (A-pose) model for a (B, 6) or (6,) shape: rest_vertices (B, V, 3),
        rest_bone_heads (B, J, 3), rest_bone_rotations (B, J, 3, 3); differentiable in the shape."""
        import torch

        m = self._model
        s = self._shape_tensor(shape)
        b = s.shape[0]
        coeffs = m._get_phenotype_blendshape_coefficients(
            s,
            torch.zeros(b, len(m.local_change_labels), dtype=self._dtype),
            torch.zeros(b, len(m.facial_action_labels), dtype=self._dtype),
        )
        rest = m.get_rest_model(coeffs)
        poses = rest["rest_bone_poses"]
        return dict(
            rest_vertices=rest["rest_vertices"],
            rest_bone_heads=rest["rest_bone_heads"],
            rest_bone_rotations=poses[..., :3, :3],
        )

    def tpose_model_torch(self, shape) -> dict:
        """The zero-pose model: rest model plus tpose_rotations (B, J, 3, 3) (world rotation of each
        bone from rest to T-pose), tpose_heads (B, J, 3) (root head at the origin) and
        tpose_vertices (B, V, 3)."""
        import torch

        rest = self.rest_model_torch(shape)
        h = rest["rest_bone_heads"]
        b, j = h.shape[:2]
        offsets = h - h[:, np.maximum(self.bone_parents, 0)]
        zero = torch.zeros(b, 3, dtype=self._dtype)
        eye = torch.eye(3, dtype=self._dtype).expand(b, 3, 3)
        local = [eye] * j
        if self.tpose:
            for stage in self._tpose_stages(h):
                g, heads = self._tree.chain(torch.stack(local, 1), offsets, zero)
                for bone, mode, a, c, target, second in stage:
                    p = self.bone_parents[bone]
                    g_p = g[:, p]
                    if mode == "keep":
                        local[bone] = g_p.transpose(-1, -2)
                        continue
                    cur = heads[:, c] - heads[:, a]
                    if second is None:
                        align = _align_one(cur, target)
                    else:
                        s_a, s_b, s_t = second
                        align = _align_two(cur, target, heads[:, s_b] - heads[:, s_a], s_t)
                    local[bone] = g_p.transpose(-1, -2) @ align @ g[:, bone]
        rot = torch.stack(local, 1)
        g, heads = self._tree.chain(rot, offsets, zero)
        trans = heads - (g @ h[..., None])[..., 0]
        verts = lbs_torch(rest["rest_vertices"], self._w_torch, g, trans)
        rest.update(tpose_rotations=g, tpose_heads=heads, tpose_vertices=verts)
        return rest

    def _tpose_stages(self, h):
        """The T-pose recipe for a batch of rest heads h (B, J, 3): stages of (bone, mode, head_a,
        head_b, target direction (B, 3), secondary) applied in order; in a stage the bones are
        independent. The segment head_a → head_b of the bone is turned onto the target by the
        smallest rotation about the bone's head ('keep' keeps the bone's rest world orientation)."""
        import torch

        t, tab = self._table, self._table["semantic"]
        stages: list[list] = [[], [], []]
        b = h.shape[0]
        for side, sign in (("L", 1.0), ("R", -1.0)):
            name = lambda key: self.bone_index(self._side_name(tab[key], side))  # noqa: E731
            x = torch.tensor([sign, 0.0, 0.0], dtype=self._dtype).expand(b, 3)
            sh, el, wr = name("shoulder"), name("elbow"), name("wrist")
            hip, kn, an = name("hip"), name("knee"), name("ankle")
            tip = self.bone_index(self._side_name(t["hand_tip"], side))
            second = None
            if t["knuckles"] is not None:
                k1, k2 = (self.bone_index(self._side_name(k, side)) for k in t["knuckles"])
                second = (k1, k2, torch.tensor([0.0, 1.0, 0.0], dtype=self._dtype).expand(b, 3))
            thigh = h[:, kn] - h[:, hip]
            thigh = torch.stack([thigh[:, 0], torch.zeros_like(thigh[:, 0]), thigh[:, 2]], -1)
            thigh = thigh / torch.linalg.norm(thigh, dim=-1, keepdim=True)
            stages[0] += [(sh, "align", sh, el, x, None), (hip, "align", hip, kn, thigh, None)]
            stages[1] += [(el, "align", el, wr, x, None), (kn, "align", kn, an, thigh, None)]
            stages[2] += [(wr, "align", wr, tip, x, second), (an, "keep", an, an, None, None)]
        return stages

    def forward_torch(self, pose=None, shape=None, translation=None, model: dict | None = None) -> dict:
        """Differentiable forward pass. ``pose`` (B, J, 3) or (J, 3) axis-angle relative to the zero
        pose (see the module docstring), ``shape`` (B, 6) or (6,), ``translation`` (B, 3) or (3,)
        (the root head). ``model``: a ``tpose_model_torch`` result to reuse. Returns torch tensors:
        vertices (B, V, 3), joints (B, J, 3), bone_transforms (B, J, 4, 4), skinning (B, J, 4, 4),
        tpose_vertices (B', V, 3)."""
        import torch

        if model is None:
            model = self.tpose_model_torch(shape)
        j = len(self.bone_names)
        if pose is None:
            pose = torch.zeros(1, j, 3, dtype=self._dtype)
        pose = torch.as_tensor(pose, dtype=self._dtype)
        if pose.dim() == 2:
            pose = pose[None]
        if pose.shape[-2:] != (j, 3):
            raise ModelError(f"An Anny pose has shape (T, {j}, 3), got {tuple(pose.shape)}.")
        b = max(pose.shape[0], model["tpose_heads"].shape[0])
        if translation is None:
            translation = torch.zeros(1, 3, dtype=self._dtype)
        translation = torch.as_tensor(translation, dtype=self._dtype).reshape(-1, 3).expand(b, 3)
        pose = pose.expand(b, j, 3)
        ht = model["tpose_heads"].expand(b, j, 3)
        gt = model["tpose_rotations"].expand(b, j, 3, 3)
        offsets = ht - ht[:, np.maximum(self.bone_parents, 0)]
        g, heads = self._tree.chain(rotvec_to_rotmat_torch(pose), offsets, translation)
        trans = heads - (g @ ht[..., None])[..., 0]
        verts = lbs_torch(model["tpose_vertices"], self._w_torch, g, trans, model.get("premultiplied"))
        world_rot = g @ gt @ model["rest_bone_rotations"].expand(b, j, 3, 3)
        return dict(
            vertices=verts,
            joints=heads,
            bone_transforms=_homogeneous(world_rot, heads),
            skinning=_homogeneous(g, trans),
            tpose_vertices=model["tpose_vertices"],
        )

    # --- numpy API ---------------------------------------------------------------------------------

    def _model_for(self, shape) -> dict:
        """Cached zero-pose model of one shape (no gradients)."""
        import torch

        s = self.default_shape() if shape is None else np.asarray(shape, dtype=np.float64)
        if s.shape != (self.shape_size,):
            raise ModelError(f"An Anny shape vector has {self.shape_size} values, got shape {s.shape}.")
        key = s.tobytes()
        if key not in self._tpose_cache:
            if len(self._tpose_cache) >= 4:  # each entry holds a (V, 4J) matrix (~45 MB)
                self._tpose_cache.pop(next(iter(self._tpose_cache)))
            with torch.no_grad():
                model = self.tpose_model_torch(s)
                model["premultiplied"] = lbs_premultiply(model["tpose_vertices"][0], self._w_torch)
                self._tpose_cache[key] = model
        return self._tpose_cache[key]

    def rest_vertices(self, shape: np.ndarray | None = None) -> np.ndarray:
        """(V, 3) Anny's own rest (A-pose) vertices, in Anny's frame (root head not moved)."""
        return self._model_for(shape)["rest_vertices"][0].numpy().copy()

    def tpose_vertices(self, shape: np.ndarray | None = None) -> np.ndarray:
        """(V, 3) vertices of the zero pose (T-pose unless ``tpose=False``), root head at the origin."""
        return self._model_for(shape)["tpose_vertices"][0].numpy().copy()

    def tpose_joints(self, shape: np.ndarray | None = None) -> np.ndarray:
        """(J, 3) bone heads in the zero pose."""
        return self._model_for(shape)["tpose_heads"][0].numpy().copy()

    def forward(
        self,
        pose: np.ndarray | None = None,
        shape: np.ndarray | None = None,
        translation: np.ndarray | None = None,
        chunk: int = 128,
    ) -> BodyOutput:
        """Pose the body: ``pose`` (J, 3) or (T, J, 3), ``translation`` (3,) or (T, 3). Batches run as
        one torch call per ``chunk`` frames."""
        import torch

        j = len(self.bone_names)
        single = pose is None or np.ndim(pose) == 2
        p = np.zeros((1, j, 3)) if pose is None else np.asarray(pose, dtype=np.float64)
        if p.shape[-2:] != (j, 3) or p.ndim not in (2, 3):
            raise ModelError(f"An Anny pose has shape ({j}, 3) or (T, {j}, 3), got {p.shape}.")
        p = p.reshape(-1, j, 3)
        t = np.zeros((1, 3)) if translation is None else np.asarray(translation, dtype=np.float64)
        if t.shape[-1:] != (3,) or t.ndim not in (1, 2):
            raise ModelError(f"A translation has shape (3,) or (T, 3), got {t.shape}.")
        t = t.reshape(-1, 3)
        n = max(len(p), len(t))
        if len(p) not in (1, n) or len(t) not in (1, n):
            raise ModelError(f"Pose ({len(p)} frames) and translation ({len(t)}) batch sizes differ.")
        p = np.array(np.broadcast_to(p, (n, j, 3)))
        t = np.array(np.broadcast_to(t, (n, 3)))
        model = self._model_for(shape)
        parts = []
        with torch.no_grad():
            for start in range(0, n, chunk):
                out = self.forward_torch(
                    torch.from_numpy(np.ascontiguousarray(p[start : start + chunk])),
                    translation=torch.from_numpy(np.ascontiguousarray(t[start : start + chunk])),
                    model=model,
                )
                parts.append({k: out[k].numpy() for k in ("vertices", "bone_transforms", "joints", "skinning")})
        res = {k: np.concatenate([q[k] for q in parts]) for k in parts[0]}
        if single and n == 1:
            res = {k: v[0] for k, v in res.items()}
        return BodyOutput(**res)

    def vertex_normals(self, vertices: np.ndarray) -> np.ndarray:
        return vertex_normals(vertices, self.faces)

    # --- conversion to / from Anny's own pose parameters -------------------------------------------

    def anny_pose_parameters(self, pose, shape=None, translation=None):
        """Anny "local-ref" delta transforms (T, J, 4, 4) torch that make ``anny.Anny()`` pose its
        bones exactly as ``forward(pose, shape, translation)`` does (pass them with
        ``pose_parameterization="local-ref"``, Anny's default)."""
        import torch

        with torch.no_grad():
            out = self.forward_torch(pose, translation=translation, model=self._model_for(shape))
            w = out["bone_transforms"]
            rot, head = w[..., :3, :3], w[..., :3, 3]
            u = self._reference_orientations(shape).expand_as(rot)
            par = np.maximum(self.bone_parents, 0)
            d = u[:, par] @ rot[:, par].transpose(-1, -2) @ rot @ u.transpose(-1, -2)
            d[:, 0] = u[:, 0] @ rot[:, 0] @ u[:, 0].transpose(-1, -2)
            delta = torch.zeros(rot.shape[:2] + (4, 4), dtype=self._dtype)
            delta[..., :3, :3] = d
            delta[..., 3, 3] = 1.0
            delta[:, 0, :3, 3] = (u[:, 0] @ head[:, 0, :, None])[..., 0]
        return delta

    def _reference_orientations(self, shape):
        m = self._model
        if m.reference_bone_orientations is not None:
            return m.reference_bone_orientations.to(self._dtype)[None]
        return self._model_for(shape)["rest_bone_rotations"]

    def pose_from_anny(self, pose_parameters, shape=None) -> tuple[np.ndarray, np.ndarray]:
        """(pose (T, J, 3), translation (T, 3)) of this adapter from Anny "local-ref" delta
        transforms (T, J, 4, 4); only the deltas' rotations and the root's translation are read."""
        import torch

        m = self._model
        model = self._model_for(shape)
        with torch.no_grad():
            deltas = torch.as_tensor(pose_parameters, dtype=self._dtype)
            rest_poses = _homogeneous(model["rest_bone_rotations"], model["rest_bone_heads"])
            _, world = m.get_bone_transforms(deltas, rest_poses, pose_parameterization="local-ref")
            rot = world[..., :3, :3]
            g = rot @ model["rest_bone_rotations"].transpose(-1, -2) @ model["tpose_rotations"].transpose(-1, -2)
            par = np.maximum(self.bone_parents, 0)
            local = g[:, par].transpose(-1, -2) @ g
            local[:, 0] = g[:, 0]
        return rotmat_to_rotvec(local.numpy()), world[:, 0, :3, 3].numpy().copy()


def _homogeneous(rot, trans):
    import torch

    top = torch.cat([rot, trans[..., None]], dim=-1)
    bottom = torch.zeros(rot.shape[:-2] + (1, 4), dtype=rot.dtype)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def _align_one(a, b):
    """Smallest rotation (B, 3, 3) turning direction a (B, 3) onto direction b (B, 3)."""
    import torch

    a = a / torch.linalg.norm(a, dim=-1, keepdim=True)
    b = b / torch.linalg.norm(b, dim=-1, keepdim=True)
    axis = torch.linalg.cross(a, b)
    s = torch.linalg.norm(axis, dim=-1, keepdim=True)
    c = (a * b).sum(-1, keepdim=True)
    angle = torch.atan2(s, c)
    axis = axis / torch.clamp(s, min=1e-12)
    return rotvec_to_rotmat_torch(axis * angle)


def _align_two(a, b, a2, b2):
    """Rotation turning a onto b exactly and a2 as close as possible onto b2 (orthonormal frames)."""
    import torch

    def frame(x, y):
        x = x / torch.linalg.norm(x, dim=-1, keepdim=True)
        y = y - (x * y).sum(-1, keepdim=True) * x
        y = y / torch.linalg.norm(y, dim=-1, keepdim=True)
        return torch.stack([x, y, torch.linalg.cross(x, y)], dim=-1)

    return frame(b, b2) @ frame(a, a2).transpose(-1, -2)
