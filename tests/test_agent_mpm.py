import numpy as np
import pytest

from agent_worker.perception.mpm import MemoryProxyMap, MpmConfig


def _map(**kw) -> MemoryProxyMap:
    return MemoryProxyMap(MpmConfig(grid=64, crop=16, sigma=1.0, px_per_unit=10.0, **kw))


def test_marker_is_a_unit_gaussian_at_the_position():
    m = _map()
    m.add((0.0, 0.0))  # latent origin = grid centre (32, 32)
    assert m.density[32, 32] == pytest.approx(1.0)
    assert m.density[32, 33] == pytest.approx(np.exp(-0.5), rel=1e-5)  # sigma = 1 px
    assert m.density[32, 36] == 0.0  # truncated beyond 3 sigma
    assert m.density.sum() == pytest.approx(2 * np.pi, rel=0.02)


def test_density_accumulates_with_repeated_visits():
    m = _map()
    for _ in range(5):
        m.add((0.5, -0.5))
    assert m.density_at((0.5, -0.5)) == pytest.approx(5.0)
    assert m.steps == 5


def test_crop_is_centred_on_latest_position_with_three_channels():
    m = _map()
    m.add((0.0, 0.0))  # pixel (32, 32)
    m.add((0.5, 0.0))  # pixel (37, 32): 5 px right of the first visit
    crop = m.render_crop()
    assert crop.shape == (3, 16, 16)
    assert crop[2, 8, 8] == pytest.approx(1.0) and crop[2, 8, 3] < 1e-4  # current marker only at the centre
    assert crop[0, 8, 8] == pytest.approx(1.0 / m.config.density_scale, rel=1e-4)
    assert crop[0, 8, 3] == pytest.approx(crop[0, 8, 8], rel=1e-4)  # the older visit, 5 px left
    assert crop[1, 8, 8] > crop[1, 8, 3] > 0  # recency channel: newer visits weigh more
    m.add((2.0, 0.0))  # 20 px further right: the old visits leave the 16 px crop
    assert m.render_crop()[0, :, :4].sum() == 0


def test_crop_at_the_border_is_zero_padded():
    m = _map()
    m.add((3.15, 3.15))  # pixel (63.5, 63.5): the map's bottom-right corner
    crop = m.render_crop()
    assert crop.shape == (3, 16, 16)
    assert crop[0, :7, :7].sum() > 0  # the inside part of the map is upper-left of the centre
    assert np.all(crop[0, 9:, :] == 0) and np.all(crop[0, :, 9:] == 0)  # outside the grid reads zero
    # entirely off the map: no marker is added, the crop follows and reads zero
    m2 = _map()
    m2.add((100.0, 100.0))
    assert m2.density.sum() == 0
    assert m2.render_crop()[0].sum() == 0 and m2.render_crop()[2].max() == pytest.approx(1.0)


def test_crop_resizes_to_the_observation_size():
    m = _map()
    m.add((0.0, 0.0))
    assert m.render_crop((40, 30)).shape == (3, 30, 40)


def test_remove_and_fill_region():
    m = _map()
    m.add((0.0, 0.0))
    m.add((2.0, 0.0))
    m.remove_region((0.0, 0.0), radius_px=4)
    assert m.density_at((0.0, 0.0)) == 0.0
    assert m.density_at((2.0, 0.0)) == pytest.approx(1.0)
    m.fill_region((-1.0, -1.0), radius_px=3)
    assert m.density_at((-1.0, -1.0)) == pytest.approx(m.config.density_scale)
    assert m.render_crop()[0].max() <= 1.0


def test_reset_clears_everything():
    m = _map()
    m.add((0.0, 0.0))
    m.reset()
    assert m.density.sum() == 0 and m.position is None and m.steps == 0


def test_render_crop_has_no_subnormal_values() -> None:
    # Gaussian tails and a long-decayed recency channel underflow to subnormals, which slow the CPU's convolutions
    import numpy as np

    from agent_worker.perception.mpm import MemoryProxyMap

    m = MemoryProxyMap()
    for k in range(400):
        m.add((0.01 * (k % 50), 0.0))
    img = m.render_crop((128, 96))
    nonzero = np.abs(img[img != 0])
    assert nonzero.size and nonzero.min() >= np.finfo(np.float32).tiny


def test_a_visit_stamps_the_truncated_gaussian_at_every_pixel_around_it() -> None:
    m = MemoryProxyMap()
    latent = (0.37, -1.21)
    m.add(latent)
    px, py = m.to_pixels(latent)
    r = 3  # ceil(3 sigma), sigma = 1
    cx, cy = int(round(px)), int(round(py))
    yy, xx = np.mgrid[cy - r : cy + r + 1, cx - r : cx + r + 1].astype(np.float32)
    expected = np.exp(-((xx - px) ** 2 + (yy - py) ** 2) / 2.0)
    assert np.array_equal(m.density[cy - r : cy + r + 1, cx - r : cx + r + 1], expected)
    outside = m.density.copy()
    outside[cy - r : cy + r + 1, cx - r : cx + r + 1] = 0
    assert not outside.any()  # nothing beyond 3 sigma
