"""The PCA space of ParamNet's latent codes (paper sections 5 and 8): shape parameters s.

``s`` is in standard deviations: component k of a garment is its projection on the k-th principal
axis divided by that axis's standard deviation over the training codes, so ``s ~ N(0, I)`` over the
training set, an edit ``pcK=+1.5`` adds 1.5 to ``s[K]`` and sampling draws ``s`` from N(0, I).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deepcloth.errors import ConfigError, ModelError

PCA_PREFIX = "pca."
"""Name prefix of the PCA tensors inside a weights file."""


@dataclass
class PcaSpace:
    mean: np.ndarray
    """(N,) mean latent code."""
    components: np.ndarray
    """(n, N) orthonormal principal axes, largest variance first."""
    std: np.ndarray
    """(n,) standard deviation of the training codes along each axis."""
    explained: np.ndarray
    """(n,) share of the latent variance each axis explains."""

    @property
    def dims(self) -> int:
        return int(len(self.std))

    @staticmethod
    def fit(latents: np.ndarray, n: int = 32) -> PcaSpace:
        """PCA of (M, N) latent codes, keeping n components (at most M - 1)."""
        z = np.asarray(latents, dtype=np.float64)
        if z.ndim != 2 or len(z) < 2:
            raise ConfigError(f"PCA needs at least two latent codes as an (M, N) array, got shape {z.shape}.")
        n = int(min(n, len(z) - 1, z.shape[1]))
        if n < 1:
            raise ConfigError("PCA needs at least one component.")
        mean = z.mean(axis=0)
        _, sv, vt = np.linalg.svd(z - mean, full_matrices=False)
        var = sv**2 / (len(z) - 1)
        std = np.sqrt(np.maximum(var[:n], 1e-12))
        return PcaSpace(mean=mean, components=vt[:n].copy(), std=std, explained=var[:n] / max(var.sum(), 1e-30))

    def to_s(self, z: np.ndarray) -> np.ndarray:
        """(…, N) codes → (…, n) shape parameters in standard deviations."""
        return ((np.asarray(z, dtype=np.float64) - self.mean) @ self.components.T) / self.std

    def to_z(self, s: np.ndarray) -> np.ndarray:
        """(…, n) shape parameters → (…, N) codes (on the PCA subspace)."""
        return self.mean + (np.asarray(s, dtype=np.float64) * self.std) @ self.components

    def to_tensors(self) -> dict:
        import torch

        return {
            PCA_PREFIX + k: torch.from_numpy(np.asarray(getattr(self, k), dtype=np.float32))
            for k in ("mean", "components", "std", "explained")
        }

    @staticmethod
    def from_tensors(tensors: dict, latent: int, source: str = "the weights file") -> PcaSpace:
        names = ("mean", "components", "std", "explained")
        missing = [PCA_PREFIX + k for k in names if PCA_PREFIX + k not in tensors]
        if missing:
            raise ModelError(f"{source} lacks the PCA tensor {missing[0]!r}.")
        a = {k: tensors[PCA_PREFIX + k].double().numpy() for k in names}
        n = a["std"].shape[0] if a["std"].ndim == 1 else -1
        want = {"mean": (latent,), "components": (n, latent), "std": (n,), "explained": (n,)}
        for k in names:
            if a[k].shape != want[k]:
                raise ModelError(
                    f"The PCA tensor {PCA_PREFIX + k!r} of {source} has shape {a[k].shape}, expected {want[k]}."
                )
        extra = sorted(set(tensors) - {PCA_PREFIX + k for k in names})
        if extra:
            raise ModelError(f"{source} holds an unknown PCA tensor {extra[0]!r}.")
        return PcaSpace(**a)
