"""The garment representation (paper sections 4, 5, 7, 9): UV layouts (body atlas, cylinder),
garment mesh <-> UV maps, bi-distance mask fields, map -> mesh with seam stitching, and real
MakeHuman garments. See docs/representation.md."""
from __future__ import annotations

from deepcloth.garment.layout import RESOLUTIONS, BodyAtlasLayout, CylinderLayout, Raster, body_surface_maps, texel_uv
from deepcloth.garment.maps import GarmentMaps, encode_posed, encode_tpose, load_maps, make_layout, save_maps
from deepcloth.garment.masks import FieldVariant, bidistance, mask_from_field
from deepcloth.garment.mesh_from_map import MapMesh, build_map_mesh, decode, decode_arrays, map_mesh
from deepcloth.garment.types import GarmentType, garment_type

__all__ = [
    "RESOLUTIONS",
    "BodyAtlasLayout",
    "CylinderLayout",
    "Raster",
    "texel_uv",
    "body_surface_maps",
    "GarmentMaps",
    "encode_tpose",
    "encode_posed",
    "save_maps",
    "load_maps",
    "make_layout",
    "FieldVariant",
    "bidistance",
    "mask_from_field",
    "MapMesh",
    "build_map_mesh",
    "map_mesh",
    "decode",
    "decode_arrays",
    "GarmentType",
    "garment_type",
]
