"""Mesh figures: ray casting against the analytic projection of a square; grid layout."""

import numpy as np
import trimesh

from mvgnerf.data.camera import Camera, View
from mvgnerf.report.figures import grid, render_mesh


def test_render_mesh_covers_exactly_the_projection_of_a_square():
    # a camera at the origin looking along +z, a square [-1, 1]^2 at z = 4: with f = 20 px
    # and the principal point at (32, 24) it projects to u in [27, 37], v in [19, 29]
    cam = Camera.pinhole(64, 48, 20.0, 20.0, 32.0, 24.0)
    view = View("v.png", cam, np.hstack([np.eye(3), np.zeros((3, 1))]))
    v = np.array([[-1, -1, 4], [1, -1, 4], [1, 1, 4], [-1, 1, 4]], dtype=float)
    mesh = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)
    img = render_mesh(mesh, view)
    hit = img.min(axis=-1) < 0.999
    jj, ii = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    inside = (jj > 27) & (jj < 37) & (ii > 19) & (ii < 29)
    assert np.array_equal(hit, inside)
    # head-on lighting of a face: one shade everywhere on it
    assert np.ptp(img[hit][:, 0]) < 1e-9


def test_render_mesh_of_nothing_is_white():
    cam = Camera.pinhole(8, 6, 5.0, 5.0, 4.0, 3.0)
    view = View("v.png", cam, np.hstack([np.eye(3), np.zeros((3, 1))]))
    empty = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=int), process=False)
    assert np.all(render_mesh(empty, view) == 1.0)


def test_grid_places_cells_with_gaps_labels_and_missing_tiles():
    a = np.zeros((10, 12, 3))
    out = grid([[a, None], [a, a]], row_labels=["x", "y"], col_labels=["p", "q"], gap=4, label_height=18,
               row_label_width=30)
    assert out.shape == (18 + 2 * (4 + 10), 30 + 2 * (4 + 12), 3)
    top = 18 + 4  # first row of cells
    np.testing.assert_array_equal(out[top:top + 10, 34:46], 0.0)  # the first cell, black
    np.testing.assert_allclose(out[top:top + 10, 50:62], 0.85)  # the missing one, grey
