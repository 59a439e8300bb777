"""Visibility carving: points in front of an observed return are free space; points behind a
return, beside it by more than one pixel, or along rays without a return are kept."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from diffssc_runtime.errors import InputError
from diffssc_runtime.visibility import RangeImage, VisibilityConfig, free_space_mask


def _wall(distance: float = 10.0) -> np.ndarray:
    """A dense wall x = distance, |y| <= 5, |z| <= 2 (sensor at the origin)."""
    y, z = np.meshgrid(np.linspace(-5, 5, 400), np.linspace(-2, 2, 160))
    return np.stack([np.full(y.size, distance), y.ravel(), z.ravel()], axis=1)  # [N, 3]


def test_front_is_free_behind_and_aside_are_kept() -> None:
    wall = _wall()
    q = np.array([
        [5.0, 0.0, 0.0],    # in front of the wall on an observed ray -> free
        [9.5, 1.0, 0.5],    # 0.5 m in front -> free
        [9.95, 0.0, 0.0],   # within the 0.1 m margin -> kept
        [12.0, 0.0, 0.0],   # behind the wall (occluded) -> kept
        [5.0, 0.0, 5.0],    # above the wall: no return on that ray -> kept
        [-5.0, 0.0, 0.0],   # opposite direction, no returns -> kept
    ])
    np.testing.assert_array_equal(free_space_mask(wall, q), [True, True, False, False, False, False])


def test_neighbourhood_minimum_protects_depth_edges() -> None:
    """A near object in front of a far wall: points just beside the object's silhouette at the
    far wall's depth are not carved by the far wall's pixels next to the object."""
    far = _wall(20.0)
    pole = np.stack([np.full(200, 5.0), np.zeros(200), np.linspace(-2, 2, 200)], axis=1)  # x = 5 m, y = 0
    img = RangeImage(np.concatenate([far, pole]))
    # on the pole's own rays, between the sensor and the pole: free
    assert img.free_space(np.array([[3.0, 0.0, 0.0]]))[0]
    # a point at 6 m on a ray one pixel beside the pole: the 3 x 3 minimum (5 m) protects it
    az = np.radians(0.35)
    assert not img.free_space(np.array([[6.0 * np.cos(az), 6.0 * np.sin(az), 0.0]]))[0]


@settings(max_examples=30, deadline=None)
@given(st.floats(2.0, 40.0), st.floats(-170.0, 170.0), st.floats(0.05, 0.95))
def test_points_on_observed_rays(distance: float, azimuth_deg: float, frac: float) -> None:
    """On the ray of an observed return, a point at fraction `frac` of its range is free iff it
    lies more than the margin in front; the return itself never is."""
    a = np.radians(azimuth_deg)
    rng = np.random.default_rng(0)
    jitter = rng.normal(0, 0.01, (50, 3))
    ret = np.array([distance * np.cos(a), distance * np.sin(a), 0.0]) + jitter * [1, 1, 0]  # [50, 3]
    cfg = VisibilityConfig()
    img = RangeImage(ret, cfg)
    q = np.array([[frac * distance * np.cos(a), frac * distance * np.sin(a), 0.0]])
    r_min = np.linalg.norm(ret, axis=1).min()
    assert img.free_space(q)[0] == (frac * distance < r_min - cfg.margin)
    assert not img.free_space(ret).any()


def test_empty_query_and_bad_input() -> None:
    assert free_space_mask(_wall(), np.zeros((0, 3))).shape == (0,)
    with pytest.raises(InputError, match="non-empty scan"):
        free_space_mask(np.zeros((0, 3)), np.zeros((1, 3)))
    with pytest.raises(InputError, match="azimuth_res_deg"):
        VisibilityConfig(azimuth_res_deg=0.0)
    with pytest.raises(InputError, match="margin"):
        VisibilityConfig(margin=-1.0)
