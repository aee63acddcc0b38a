"""The garment space of one layout family: ParamNet + its PCA space + the named style directions.

One call each way: ``maps → z`` (:meth:`GarmentSpace.encode`), ``z ↔ s`` (``to_s`` / ``to_z``),
``z → maps`` (:meth:`GarmentSpace.decode`) and ``maps → mesh`` (``garment.mesh_from_map.maps_to_mesh``).

Named directions (paper section 8, made semantic): for each garment kind and each of its style
parameters, a least-squares regression of the parameter on the training garments' PCA coordinates
gives a gradient ``a`` (parameter ≈ a·s + b); the edit ``name=+t`` moves ``s`` by ``t · a / |a|²``,
the shortest move that changes the predicted parameter by ``t`` (parameters are normalised to
[0, 1], so ``sleeve_length=-0.5`` asks for half the range shorter).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deepcloth.errors import ConfigError, ModelError
from deepcloth.garment.config import DEFAULT_REPRESENTATION, RepresentationConfig
from deepcloth.garment.types import garment_type
from deepcloth.nets.paramnet import DIRECTION_PREFIX

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
"""Where the shipped weights and model cards are."""

EDIT_NAMES: dict[str, str] = {
    "sleeve_length": "sleeve",
    "hem_length": "hem",
    "leg_length": "leg",
    "skirt_length": "length",
    "opening": "opening",
    "looseness": "looseness",
    "flare": "flare",
    "waist": "waist",
    "neck_depth": "neck_depth",
    "neck_width": "neck_width",
}
"""Edit name → the data factory's style parameter it moves (``synth.garments.STYLE_PARAMS``)."""

PARAM_EDIT = {v: k for k, v in EDIT_NAMES.items()}

MAX_PC_EDIT = 4.0
"""The largest |pcK| step accepted (standard deviations): beyond, the decoder is far outside its data."""

MAX_NAMED_EDIT = 1.0
"""The largest |named edit| accepted (parameters span [0, 1])."""


def default_weights(layout: str) -> Path:
    return WEIGHTS_DIR / f"paramnet_{layout}.safetensors"


RIDGE_GRID = (0.01, 0.1, 1.0, 10.0, 100.0)
"""Ridge strengths tried per direction, times the number of garments (the PCA coordinates are
unit-variance); the one with the smallest 5-fold cross-validated error on the training garments is
kept (a fixed 0.01 fitted 96 skirts' length with train r² 0.88 and validation r² 0.46)."""
RIDGE_FOLDS = 5


def _ridge(x: np.ndarray, y: np.ndarray, lam: float) -> np.ndarray:
    """Least squares of y on x (last column the constant, not penalised) with ridge ``lam``."""
    reg = np.eye(x.shape[1]) * lam
    reg[-1, -1] = 0.0
    return np.linalg.solve(x.T @ x + reg, x.T @ y)


def _ridge_strength(x: np.ndarray, y: np.ndarray) -> float:
    """The ridge strength of ``RIDGE_GRID`` (× garments) with the least cross-validated squared error
    (folds by garment order, ``i % RIDGE_FOLDS``)."""
    n = len(y)
    fold = np.arange(n) % RIDGE_FOLDS
    best, best_err = RIDGE_GRID[0] * n, np.inf
    for g in RIDGE_GRID:
        lam, err = g * n, 0.0
        for k in range(RIDGE_FOLDS):
            tr, te = fold != k, fold == k
            if te.sum() == 0 or tr.sum() < 2:
                continue
            err += float(((x[te] @ _ridge(x[tr], y[tr], g * tr.sum()) - y[te]) ** 2).sum())
        if err < best_err:
            best, best_err = lam, err
    return best


def fit_directions(s: np.ndarray, kinds: list[str], styles: list[dict[str, float]], min_count: int = 8) -> dict:
    """{kind: {param: (gradient (n,), offset, r2)}} from training garments' PCA coordinates ``s``
    (M, n), kinds and style dicts (ridge regression, its strength chosen by cross-validation on
    these garments); kinds with fewer than ``min_count`` garments get none."""
    s = np.asarray(s, dtype=np.float64)
    out: dict[str, dict[str, tuple[np.ndarray, float, float]]] = {}
    for kind in sorted(set(kinds)):
        idx = [i for i, k in enumerate(kinds) if k == kind]
        if len(idx) < min_count:
            continue
        x = np.hstack([s[idx], np.ones((len(idx), 1))])
        for p in styles[idx[0]]:
            y = np.array([styles[i][p] for i in idx], dtype=np.float64)
            coef = _ridge(x, y, _ridge_strength(x, y))
            pred = x @ coef
            ss = float(((y - y.mean()) ** 2).sum())
            r2 = 1.0 - float(((y - pred) ** 2).sum()) / ss if ss > 0 else 0.0
            out.setdefault(kind, {})[p] = (coef[:-1], float(coef[-1]), r2)
    return out


def direction_r2(directions: dict, s: np.ndarray, kinds: list[str], styles: list[dict[str, float]]) -> dict:
    """{kind: {param: r²}} of the fitted directions' predictions on other garments (held out)."""
    s = np.asarray(s, dtype=np.float64)
    out: dict[str, dict[str, float]] = {}
    for kind, params in directions.items():
        idx = [i for i, k in enumerate(kinds) if k == kind]
        if len(idx) < 2:
            continue
        for p, (grad, off, _) in params.items():
            y = np.array([styles[i][p] for i in idx])
            pred = s[idx] @ grad + off
            ss = float(((y - y.mean()) ** 2).sum())
            out.setdefault(kind, {})[p] = 1.0 - float(((y - pred) ** 2).sum()) / ss if ss > 0 else 0.0
    return out


def kind_stats(s: np.ndarray, kinds: list[str]) -> str:
    """JSON of the per-kind mean and std of PCA coordinates ``s`` (for the weights' metadata)."""
    s = np.asarray(s, dtype=np.float64)
    out = {}
    for k in sorted(set(kinds)):
        idx = [i for i, x in enumerate(kinds) if x == k]
        out[k] = {"mean": np.round(s[idx].mean(0), 5).tolist(), "std": np.round(s[idx].std(0) + 1e-6, 5).tolist()}
    return json.dumps(out)


def direction_tensors(directions: dict) -> tuple[dict, str]:
    """Tensors and a JSON summary (offsets, r²) of fitted directions, for the weights file."""
    import torch

    tensors, summary = {}, {}
    for kind, params in directions.items():
        for p, (grad, off, r2) in params.items():
            tensors[f"{DIRECTION_PREFIX}{kind}.{p}"] = torch.from_numpy(np.asarray(grad, dtype=np.float32))
            summary.setdefault(kind, {})[p] = {"offset": off, "r2": r2}
    return tensors, json.dumps(summary, sort_keys=True)


@dataclass
class GarmentSpace:
    layout: str
    net: object
    pca: object
    directions: dict = field(default_factory=dict)
    """{kind: {param: (gradient (n,), offset, r2)}}."""
    kind_stats: dict = field(default_factory=dict)
    """{kind: (mean (n,), std (n,))} of the training garments' PCA coordinates, for sampling a kind."""
    path: Path | None = None

    # -- loading -------------------------------------------------------------------------------
    @staticmethod
    def load(path: str | Path | None = None, layout: str | None = None) -> GarmentSpace:
        """The space in a weights file (default: the shipped one of ``layout``)."""
        from deepcloth.nets import paramnet as pn
        from deepcloth.nets.weights import load_tensors, read_metadata

        if path is None:
            if layout is None:
                raise ConfigError("GarmentSpace.load needs a weights path or a layout.")
            path = default_weights(layout)
            if not path.is_file():
                raise ModelError(
                    f"No ParamNet weights for the {layout} layout are installed ({path}); train them with "
                    "`deepcloth train paramnet` (docs/paramnet.md)."
                )
        path = Path(path)
        net, pca = pn.load(path)
        if layout is not None and net.cfg.layout != layout:
            raise ModelError(f"{str(path)!r} holds ParamNet weights of the {net.cfg.layout} layout, not {layout}.")
        if pca is None:
            raise ModelError(f"{str(path)!r} holds no PCA space; it is a checkpoint, not finished weights.")
        meta = read_metadata(path)
        directions: dict = {}
        if "directions" in meta:
            tensors, _ = load_tensors(path)
            try:
                summary = json.loads(meta["directions"])
            except json.JSONDecodeError:
                raise ModelError(f"The style directions stored in {str(path)!r} are not JSON.") from None
            for kind, params in summary.items():
                for p, info in params.items():
                    t = tensors.get(f"{DIRECTION_PREFIX}{kind}.{p}")
                    if t is None or tuple(t.shape) != (pca.dims,):
                        raise ModelError(
                            f"The style direction {kind}.{p} of {str(path)!r} is missing or of the wrong size."
                        )
                    directions.setdefault(kind, {})[p] = (t.double().numpy(), float(info["offset"]), float(info["r2"]))
        stats = {}
        if "kind_stats" in meta:
            try:
                raw = json.loads(meta["kind_stats"])
                stats = {
                    k: (np.asarray(v["mean"], dtype=np.float64), np.asarray(v["std"], dtype=np.float64))
                    for k, v in raw.items()
                }
            except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                raise ModelError(f"The kind statistics stored in {str(path)!r} are unreadable.") from None
            if any(m.shape != (pca.dims,) or sd.shape != (pca.dims,) for m, sd in stats.values()):
                raise ModelError(f"The kind statistics stored in {str(path)!r} do not fit its PCA space.")
        return GarmentSpace(layout=net.cfg.layout, net=net, pca=pca, directions=directions, kind_stats=stats, path=path)

    # -- the calls -----------------------------------------------------------------------------
    def encode(self, maps: list) -> np.ndarray:
        """Maps (``GarmentMaps`` of this layout) → (B, N) latent codes."""
        import torch

        from deepcloth.garment.tensors import maps_to_tensors

        t = maps_to_tensors(maps)
        if t["tpose"].shape[-1] != self.net.cfg.resolution:
            raise ConfigError(
                f"ParamNet was trained at R{self.net.cfg.resolution}; these maps are R{t['tpose'].shape[-1]} "
                "(set representation.resolution to match)."
            )
        with torch.no_grad():
            return self.net.encode(t["tpose"], t["field"], t["mask"]).double().numpy()

    def decode_arrays(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, N) codes → (B, C, R, R) maps and (B, 1, R, R) fields as float64 arrays."""
        import torch

        with torch.no_grad():
            m, f = self.net.decode(torch.as_tensor(np.atleast_2d(z), dtype=torch.float32))
        return m.double().numpy(), f.double().numpy()

    def decode(
        self,
        z: np.ndarray,
        kind: str,
        shape: np.ndarray,
        body,
        config: RepresentationConfig = DEFAULT_REPRESENTATION,
    ) -> list:
        """(B, N) codes → ``GarmentMaps`` of type ``kind`` on body ``shape`` (decode them to meshes with
        ``maps_to_mesh``)."""
        from deepcloth.garment.tensors import tensors_to_maps

        m, f = self.decode_arrays(z)
        return tensors_to_maps(m, f, kind=kind, shape=shape, body=body, config=config)

    def to_s(self, z: np.ndarray) -> np.ndarray:
        return self.pca.to_s(z)

    def to_z(self, s: np.ndarray) -> np.ndarray:
        return self.pca.to_z(s)

    def sample(self, kind: str | None, n: int, seed: int = 0, spread: float = 1.0) -> np.ndarray:
        """(n, dims) PCA coordinates: around the training garments of ``kind`` (their mean and
        spread per component), or of the whole family (N(0, I)) when ``kind`` is None."""
        rng = np.random.default_rng(seed)
        eps = rng.standard_normal((int(n), self.pca.dims)) * float(spread)
        if kind is None:
            return eps
        dk = data_kind(kind)
        if dk not in self.kind_stats:
            have = ", ".join(sorted(self.kind_stats)) or "none"
            raise ConfigError(f"This {self.layout} space has no {kind} garments to sample around; it has {have}.")
        mean, std = self.kind_stats[dk]
        return mean + eps * std

    # -- edits ---------------------------------------------------------------------------------
    def edit_names(self, kind: str) -> list[str]:
        """The named edits this space supports for a garment kind."""
        return [PARAM_EDIT.get(p, p) for p in self.directions.get(data_kind(kind), {})]

    def predict_style(self, s: np.ndarray, kind: str) -> dict[str, float]:
        """The style parameters the regressions read off PCA coordinates ``s`` (n,)."""
        s = np.asarray(s, dtype=np.float64)
        return {
            PARAM_EDIT.get(p, p): float(g @ s + b) for p, (g, b, _) in self.directions.get(data_kind(kind), {}).items()
        }

    def edit_step(self, kind: str, param: str) -> np.ndarray:
        """The shortest move of s that changes the predicted ``param`` by 1 and keeps every other
        parameter of the kind's directions where it was (least norm under those constraints)."""
        dirs = self.directions[data_kind(kind)]
        names = list(dirs)
        a = np.stack([dirs[p][0] for p in names])
        target = np.zeros(len(names))
        target[names.index(param)] = 1.0
        gram = a @ a.T + 1e-9 * np.eye(len(names))
        return a.T @ np.linalg.solve(gram, target)

    def edit(self, s: np.ndarray, kind: str, edits: list[tuple[str, float]]) -> np.ndarray:
        """``s`` (n,) moved by each edit: ('pcK', steps in standard deviations) or (name, change of
        the named style parameter). Unknown names and out-of-range values are ConfigErrors listing
        what exists."""
        s = np.array(s, dtype=np.float64)
        dk = data_kind(kind)
        for name, value in edits:
            if name.startswith("pc") and name[2:].isdigit():
                k = int(name[2:])
                if not 0 <= k < self.pca.dims:
                    raise ConfigError(f"Edit {name}: the PCA space has components pc0 … pc{self.pca.dims - 1}.")
                if not abs(value) <= MAX_PC_EDIT:
                    raise ConfigError(
                        f"Edit {name}={value:+g}: a PCA step must lie within ±{MAX_PC_EDIT:g} standard deviations."
                    )
                s[k] += value
                continue
            names = self.edit_names(kind)
            param = EDIT_NAMES.get(name, name)
            if param not in self.directions.get(dk, {}):
                listed = ", ".join(names) if names else "none"
                raise ConfigError(
                    f"Unknown edit {name!r} for a {kind} garment; its named edits are {listed} "
                    f"(or pc0 … pc{self.pca.dims - 1})."
                )
            if not abs(value) <= MAX_NAMED_EDIT:
                raise ConfigError(
                    f"Edit {name}={value:+g}: a named edit must lie within ±{MAX_NAMED_EDIT:g} (parameters span 0 … 1)."
                )
            s = s + value * self.edit_step(dk, param)
        return s


def data_kind(kind: str) -> str:
    """The data factory's kind a garment type's edits come from (the five procedural kinds)."""
    t = garment_type(kind).value
    if t in ("tshirt", "shirt", "long_sleeve", "front_open"):
        return "upper"
    if t == "shorts":
        return "pants"
    return t


def parse_edits(items: list[str] | tuple[str, ...]) -> list[tuple[str, float]]:
    """'name=+0.5' strings → (name, value) pairs (ConfigError for a malformed one)."""
    out = []
    for item in items:
        name, sep, value = str(item).partition("=")
        name = name.strip()
        try:
            v = float(value)
        except ValueError:
            v = float("nan")
        if not sep or not name or not np.isfinite(v):
            raise ConfigError(f"An edit is NAME=VALUE (e.g. sleeve_length=-0.5 or pc0=+1.5), got {item!r}.")
        out.append((name, v))
    return out


def valid_texels(maps, body) -> np.ndarray:
    """(R, R) texels a garment of ``maps``' layout can cover (the body atlas's islands; the cylinder's disc)."""
    from deepcloth.garment.maps import maps_layout

    return np.asarray(maps_layout(maps, body).rasterize(maps.resolution).valid, dtype=bool)


BORDER_EDITS = frozenset({"sleeve", "hem", "leg", "length", "opening", "waist", "neck_depth", "neck_width"})
"""Style parameters that move a garment's border (a cuff, a hem, a neckline, a front opening): their
edits change the map only near where the mask changes (``transfer_edit``'s ``local``)."""

MIN_DISTANCE = 0.002
"""The least normal distance (m) an edited body-atlas garment keeps from the body (encode's
``min_distance``)."""


def transfer_edit(direct, before, after, body, min_change: int = 12, local: bool = False, grow: int = 4):
    """The edit ``before → after`` (two decodes of the space) applied to the directly mapped garment
    ``direct``, so that what the network does not reproduce of the garment (its own detail) is kept
    and only what the edit changes changes. Where the edit acts (the texels whose decoded mask
    changes, in connected patches of at least ``min_change`` texels so that the decodes' own flicker
    is no edit, grown by one texel) the mask is the edited decode's; elsewhere it is the direct one,
    and the field is that mask's (the field is a distance to the nearest border: adding the decodes'
    field difference would open holes far from any change). The map moves by the decodes'
    difference (the edited decode's value where texels are added): everywhere, or with ``local``
    (edits that only move a border) within ``grow`` texels of where the mask changes, since the
    decoder's map answers a sleeve edit with ripples over the whole garment. On the body atlas the
    distance stays at least ``MIN_DISTANCE``."""
    import cv2

    valid = valid_texels(direct, body)
    changed = (before.mask ^ after.mask) & valid
    n, lab, stats, _ = cv2.connectedComponentsWithStats(changed.astype(np.uint8), connectivity=4)
    keep = np.zeros(n, dtype=bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_change
    region = cv2.dilate(keep[lab].astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    mask = np.where(region, after.mask, direct.mask) & valid
    # the decodes' difference only where both hold the texel (outside its mask a decode's map is 0:
    # a texel the direct garment has and the unedited decode lacks took the whole edited value as a
    # "difference", and a skirt lengthened by skirt_length=+0.4 flared to twice its radius there)
    delta = np.where((before.mask & after.mask)[..., None], after.tpose - before.tpose, 0.0)
    if local:
        near = cv2.dilate(region.astype(np.uint8), np.ones((2 * grow + 1, 2 * grow + 1), np.uint8)).astype(bool)
        delta = np.where(near[..., None], delta, 0.0)
    tpose = np.where(direct.mask[..., None], direct.tpose + delta, after.tpose)
    if direct.layout == "body_atlas":
        tpose = np.maximum(tpose, MIN_DISTANCE)
    tpose = np.where(mask[..., None], tpose, 0.0)
    from dataclasses import replace

    return replace(direct.with_mask(mask), tpose=tpose, correspondence=None)
