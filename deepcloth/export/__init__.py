"""Exporters for animated meshes: ``gltf`` writes one GLB whose morph targets and weights
animation are a per-frame point cache (and reads it back, and runs the Khronos validator on it);
``pointcache`` writes and reads PC2 and MDD vertex caches for Blender's Mesh Cache modifier."""

from __future__ import annotations

from deepcloth.export.gltf import AnimatedMesh, read_animated_glb, validate_glb, write_animated_glb
from deepcloth.export.pointcache import read_mdd, read_pc2, write_mdd, write_pc2

__all__ = [
    "AnimatedMesh",
    "read_animated_glb",
    "validate_glb",
    "write_animated_glb",
    "read_mdd",
    "read_pc2",
    "write_mdd",
    "write_pc2",
]
