"""The garment representation (paper sections 4, 5, 7, 9): the garment vocabulary, the
representation config, UV layouts (body atlas, cylinder), garment mesh -> UV maps
(``tpose_maps``, ``shift_maps``), bi-distance mask fields, UV maps -> mesh with seam stitching
(``maps_to_mesh``), batch tensors for training, and real MakeHuman garments. See
docs/representation.md."""

from __future__ import annotations

from deepcloth.garment.config import DEFAULT_REPRESENTATION, RepresentationConfig
from deepcloth.garment.layout import RESOLUTIONS, BodyAtlasLayout, CylinderLayout, Raster, body_surface_maps, texel_uv
from deepcloth.garment.maps import (
    Correspondence,
    GarmentMaps,
    load_maps,
    make_layout,
    save_maps,
    shift_maps,
    tpose_maps,
)
from deepcloth.garment.masks import FieldVariant, bidistance, mask_from_field
from deepcloth.garment.mesh_from_map import MapMesh, build_map_mesh, map_mesh, maps_to_arrays, maps_to_mesh
from deepcloth.garment.types import GarmentType, Layout, garment_type

__all__ = [
    "DEFAULT_REPRESENTATION",
    "RepresentationConfig",
    "RESOLUTIONS",
    "BodyAtlasLayout",
    "CylinderLayout",
    "Raster",
    "texel_uv",
    "body_surface_maps",
    "Correspondence",
    "GarmentMaps",
    "tpose_maps",
    "shift_maps",
    "save_maps",
    "load_maps",
    "make_layout",
    "FieldVariant",
    "bidistance",
    "mask_from_field",
    "MapMesh",
    "build_map_mesh",
    "map_mesh",
    "maps_to_mesh",
    "maps_to_arrays",
    "GarmentType",
    "Layout",
    "garment_type",
]
