"""A style probe: reads a garment's style parameters off its maps, to measure what an edit did.

It is a ridge regression per garment kind from the maps pooled to 32×32 (the masked T-pose map and
the field) to the style parameters, fitted on the training garments' own maps (not on anything
ParamNet made) and scored on the validation garments (r² per parameter, in its file's metadata).
ParamNet's named directions are fitted on PCA coordinates instead; the probe is the independent
ruler the benchmark reads the decoded garments with.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deepcloth.errors import ModelError

PROBE_SIZE = 32


def features(tpose, field, mask) -> np.ndarray:
    """(B, C, R, R), (B, 1, R, R), (B, 1, R, R) tensors or arrays → (B, F) pooled features."""
    import torch
    import torch.nn.functional as F

    t, f, m = (torch.as_tensor(a).float() for a in (tpose, field, mask))
    x = torch.cat([t * m, f, m], dim=1)
    return F.adaptive_avg_pool2d(x, PROBE_SIZE).flatten(1).double().numpy()


@dataclass
class StyleProbe:
    kinds: dict
    """{kind: dict(names, mu (F,), sd (F,), W (F, P), b (P,), r2 {name: val r²})}."""

    def predict(self, kind: str, feats: np.ndarray) -> list[dict[str, float]]:
        k = self.kinds.get(kind)
        if k is None:
            return [{} for _ in range(len(feats))]
        y = ((np.asarray(feats) - k["mu"]) / k["sd"]) @ k["W"] + k["b"]
        return [dict(zip(k["names"], row.tolist())) for row in y]

    @staticmethod
    def fit(train_feats, train_kinds, train_styles, val_feats, val_kinds, val_styles, lambdas=(1e-1, 1.0, 10.0, 100.0)):
        """Per kind, the ridge strength with the best validation r² (dual form: few garments, many
        features)."""
        kinds = {}
        for kind in sorted(set(train_kinds)):
            ti = [i for i, k in enumerate(train_kinds) if k == kind]
            vi = [i for i, k in enumerate(val_kinds) if k == kind]
            if len(ti) < 4:
                continue
            names = list(train_styles[ti[0]])
            x = np.asarray(train_feats)[ti]
            mu, sd = x.mean(0), x.std(0) + 1e-6
            xs = (x - mu) / sd
            y = np.array([[train_styles[i][n] for n in names] for i in ti])
            b = y.mean(0)
            best = None
            for lam in lambdas:
                a = np.linalg.solve(xs @ xs.T + lam * len(ti) * np.eye(len(ti)), y - b)
                w = xs.T @ a
                if vi:
                    xv = (np.asarray(val_feats)[vi] - mu) / sd
                    yv = np.array([[val_styles[i][n] for n in names] for i in vi])
                    pred = xv @ w + b
                    ss = ((yv - yv.mean(0)) ** 2).sum(0)
                    r2 = 1.0 - ((yv - pred) ** 2).sum(0) / np.maximum(ss, 1e-12)
                else:
                    r2 = np.full(len(names), np.nan)
                score = float(np.nanmean(r2)) if vi else -lam
                if best is None or score > best[0]:
                    best = (score, w, r2, lam)
            _, w, r2, lam = best
            kinds[kind] = dict(
                names=names, mu=mu, sd=sd, W=w, b=b, r2={n: float(v) for n, v in zip(names, r2)}, lam=lam
            )
        return StyleProbe(kinds)

    def save(self, path: str | Path) -> None:
        import torch

        from deepcloth.nets.weights import save_tensors

        tensors, summary = {}, {}
        for kind, k in self.kinds.items():
            for key in ("mu", "sd", "W", "b"):
                tensors[f"{kind}.{key}"] = torch.from_numpy(np.asarray(k[key], dtype=np.float64))
            summary[kind] = dict(names=k["names"], r2=k["r2"], lam=k["lam"])
        save_tensors(path, tensors, {"network": "style-probe", "kinds": json.dumps(summary)})

    @staticmethod
    def load(path: str | Path) -> StyleProbe:
        from deepcloth.nets.weights import load_tensors

        tensors, meta = load_tensors(path)
        if meta.get("network") != "style-probe":
            raise ModelError(f"{str(path)!r} is not a style probe.")
        kinds = {}
        for kind, info in json.loads(meta["kinds"]).items():
            k = dict(info)
            for key in ("mu", "sd", "W", "b"):
                name = f"{kind}.{key}"
                if name not in tensors:
                    raise ModelError(f"The style probe {str(path)!r} lacks {name!r}.")
                k[key] = tensors[name].numpy()
            kinds[kind] = k
        return StyleProbe(kinds)
