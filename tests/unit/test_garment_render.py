"""Pictures of maps and reconstructed garments (deepcloth/render/maps.py)."""

from __future__ import annotations

import numpy as np
import trimesh
from PIL import Image

from deepcloth.garment import maps_to_mesh, shift_maps, tpose_maps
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
    q = save_garment_over_body_png(
        maps_to_mesh(maps, body),
        trimesh.Trimesh(body.tpose_vertices(), body.faces, process=False),
        tmp_path / "g.png",
        views=("front",),
        size=96,
    )
    g = np.asarray(Image.open(q))
    assert g.shape[:2] == (96, 96) and (g < 250).any()


def test_field_image_is_white_at_the_border_and_signed():
    f = np.array([[-1.0, 0.0, 1.0]])
    img = field_image(f)
    assert tuple(img[0, 1]) == (255, 255, 255)
    assert img[0, 0, 2] == 255 and img[0, 0, 0] == 0  # outside blue
    assert img[0, 2, 0] == 255 and img[0, 2, 2] == 0  # inside red


def test_contact_sheets_and_videos_use_the_one_renderer(tmp_path):
    import cv2

    from deepcloth.render.palette import BODY_COLOR, GARMENT_COLORS
    from deepcloth.render.sheets import contact_sheet, render, render_frames
    from deepcloth.render.video import write_png, write_video

    ball = trimesh.creation.icosphere(2)
    meshes = [
        (ball.vertices, ball.faces, BODY_COLOR),
        (ball.vertices * 0.5 + [1.5, 0, 0], ball.faces, GARMENT_COLORS["upper"]),
    ]
    img = render(meshes, 120, "front", title="two balls")
    assert img.shape == (120, 120, 3) and (img < 250).any()
    # tight framing: both balls (3 m wide together) fill the width
    cols = np.flatnonzero((img[40:] < 250).any(axis=(0, 2)))
    assert cols[0] < 8 and cols[-1] > 111
    p = contact_sheet([("a", meshes), ("b", meshes[:1]), ("c", meshes[1:])], tmp_path / "sheet.png", cols=2, cell=100)
    assert np.asarray(Image.open(p)).shape == (200, 200, 3)
    # a video's frames share one window: a ball moving right moves in the picture
    frames = render_frames(
        [[(ball.vertices + [x, 0, 0], ball.faces, BODY_COLOR)] for x in (0.0, 2.0)], size=80, view="front"
    )
    centre = [np.flatnonzero((f < 250).any(axis=(0, 2))).mean() for f in frames]
    assert centre[1] > centre[0] + 20
    v = write_video(frames, tmp_path / "v.mp4", fps=10)
    cap = cv2.VideoCapture(str(v))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 2
    q = write_png(tmp_path / "sub" / "f.png", frames[0])
    assert np.asarray(Image.open(q)).shape == (80, 80, 3)
