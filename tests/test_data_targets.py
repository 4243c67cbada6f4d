import numpy as np
import pytest

from training.data.targets import (
    attention_targets,
    episode_target_pixels,
    gaussian_heatmap,
    grid_coords,
    project_points,
    stage_grid,
)

K = np.array([[100.0, 0.0, 41.5], [0.0, 100.0, 41.5], [0.0, 0.0, 1.0]])


def _translate(x, y, z):
    E = np.eye(4)
    E[:3, 3] = (x, y, z)
    return E


def test_hand_computed_projection_grid_and_gaussian():
    # camera point (-0.18, 0.1, 2.0): p = (100 * -0.18 + 41.5 * 2, 100 * 0.1 + 41.5 * 2, 2) = (65, 93, 2)
    pix, z = project_points(K, _translate(0, 0, 1.0), np.array([-0.18, 0.1, 1.0]))
    np.testing.assert_allclose(pix, [32.5, 46.5])
    assert z == pytest.approx(2.0)
    # crop offset (top 5, left 3), 76 px onto l1's 19x19: 4 px a cell
    # gx = (32.5 - 3 + 0.5) * 19 / 76 - 0.5 = 7, gy = (46.5 - 5 + 0.5) * 19 / 76 - 0.5 = 10
    np.testing.assert_allclose(grid_coords(pix, (5, 3), 76, (19, 19)), [7.0, 10.0])
    # on l2's 10x10: gx = 30 * 10 / 76 - 0.5, gy = 42 * 10 / 76 - 0.5
    np.testing.assert_allclose(grid_coords(pix, (5, 3), 76, (10, 10)), [3.4473684, 5.0263158], atol=1e-6)

    heat, valid = attention_targets(pix, True, (5, 3), 76, (19, 19))
    assert bool(valid) and heat.shape == (19, 19) and heat.dtype == np.float32
    assert heat.sum() == pytest.approx(1.0, abs=1e-6)
    assert np.unravel_index(heat.argmax(), heat.shape) == (10, 7)  # (row, column)
    # 7 cells from the nearest edge = 5.4 sigma: the peak is the untruncated 1 / (2 pi sigma^2)
    assert heat[10, 7] == pytest.approx(1 / (2 * np.pi * 1.3**2), rel=1e-3)
    assert heat[10, 8] / heat[10, 7] == pytest.approx(np.exp(-1 / (2 * 1.69)), rel=1e-5)
    assert heat[11, 8] / heat[10, 7] == pytest.approx(np.exp(-2 / (2 * 1.69)), rel=1e-5)


def test_validity_behind_outside_image_and_outside_crop():
    behind_pix, z = project_points(K, _translate(0, 0, -1.0), np.array([0.0, 0.0, 0.5]))
    assert z < 0 and np.all(np.isnan(behind_pix))
    heat, valid = attention_targets(behind_pix, z > 0, (4, 4), 76, (10, 10))
    assert not valid and heat.sum() == 0

    # outside the 84x84 image (col 90) -> invalid before any crop
    pix, valid = episode_target_pixels(
        np.array([[0.485, 0.0, 1.0]]), np.array([0]), K, _translate(0, 0, 0)[None], (84, 84)
    )
    np.testing.assert_allclose(pix[0], [90.0, 41.5])
    assert not valid[0]

    # inside the image, outside the crop: the crop spans left - 0.5 .. left + 75.5
    pts = np.array([[2.5, 40.0], [3.5, 40.0], [79.49, 40.0], [79.5, 40.0]])
    heat, valid = attention_targets(pts, np.ones(4, bool), (4, 4), 76, (10, 10))
    assert valid.tolist() == [False, True, True, False]
    assert heat[0].sum() == 0 and heat[3].sum() == 0
    np.testing.assert_allclose(heat[1:3].sum(axis=(1, 2)), 1.0, atol=1e-6)


def test_target_uses_next_keyframe_point_and_frame_t_camera():
    eef = np.array([[9.0, 9.0, 9.0], [9.0, 9.0, 9.0], [0.0, 0.0, 1.0]])
    E = np.stack([_translate(0.1 * t, 0, 1.0) for t in range(3)])  # camera moves each frame
    pix, valid = episode_target_pixels(eef, np.array([2, 2, 2]), K, E, (84, 84))
    # camera point (0.1 t, 0, 2): col = 100 * 0.1 t / 2 + 41.5
    np.testing.assert_allclose(pix[:, 0], [41.5, 46.5, 51.5])
    np.testing.assert_allclose(pix[:, 1], 41.5)
    assert valid.all()


def test_gaussian_is_normalised_and_batched():
    g = np.array([[[0.0, 0.0], [4.5, 2.0]]])  # a corner and an interior point, (x, y)
    h = gaussian_heatmap(g, (5, 7))
    assert h.shape == (1, 2, 5, 7)
    np.testing.assert_allclose(h.sum(axis=(-2, -1)), 1.0)
    assert np.unravel_index(h[0, 0].argmax(), (5, 7)) == (0, 0)
    assert h[0, 1, 2, 4] == pytest.approx(h[0, 1, 2, 5])  # x = 4.5 lies between columns 4 and 5


def test_stage_grids_for_76_input():
    assert [stage_grid(s) for s in ("stem", "l1", "l2", "l3", "l4")] == [(19, 19), (19, 19), (10, 10), (5, 5), (3, 3)]
    assert stage_grid("l2", 84) == (11, 11)
    with pytest.raises(ValueError):
        stage_grid("l5")
