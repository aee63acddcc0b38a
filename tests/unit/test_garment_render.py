"""Pictures of maps and reconstructed garments (deepcloth/render/maps.py)."""
from __future__ import annotations

import numpy as np
import trimesh
from PIL import Image

from deepcloth.garment import shift_maps, tpose_maps, maps_to_mesh
from deepcloth.garment.maps import maps_layout
from deepcloth.garment.procedural_simple import CylinderBody, cylinder_shell
from deepcloth.render.maps import field_image, map_images, save_garment_over_body_png, save_map_png


def test_map_png_has_one_panel_per_map(tmp_path):
    body = CylinderBody()
    shell = cylinder_shell(0.17, -0.2, 0.3, segments=96, rings=16)
    maps = tpose_maps(shell, body, resolution=64)
    valid = maps_layout(maps, body).rasterize(64).valid
    shift = shift_maps(maps, shell.vertices, body, garment_faces=shell.faces)
    panels = map_images(maps, valid, shift)
    assert [t.split()[0] for t, _ in panels] == ["mask", "bi-distance", "distance", "shift", "shift", "shift"]
    mask_img = panels[0][1]
    assert (mask_img[maps.mask] == 30).all() and (mask_img[~valid] == 255).all()
    p = save_map_png(maps, tmp_path / "maps.png", valid, shift)
    im = np.asarray(Image.open(p))
    assert im.shape[1] > 6 * 256 and im.shape[0] == 256 + 22
    q = save_garment_over_body_png(maps_to_mesh(maps, body), trimesh.Trimesh(body.tpose_vertices(), body.faces, process=False), tmp_path / "g.png", views=("front",), size=96)
    g = np.asarray(Image.open(q))
    assert g.shape[:2] == (96, 96) and (g < 250).any()


def test_field_image_is_white_at_the_border_and_signed():
    f = np.array([[-1.0, 0.0, 1.0]])
    img = field_image(f)
    assert tuple(img[0, 1]) == (255, 255, 255)
    assert img[0, 0, 2] == 255 and img[0, 0, 0] == 0  # outside blue
    assert img[0, 2, 0] == 255 and img[0, 2, 2] == 0  # inside red
