import numpy as np
import pytest

from softtrack import geometry
from softtrack.config import THESIS_OVERRIDES, TrackerConfig

SQUARE = [[10, 10], [50, 10], [50, 50], [10, 50]]


def test_jaccard_of_half_shifted_squares_is_one_third():
    a = np.array([[0, 0], [100, 0], [100, 100], [0, 100]], float)
    assert geometry.polygon_jaccard(a, a + [50, 0]) == pytest.approx(1 / 3, abs=0.01)
    assert geometry.polygon_jaccard(a, a) == pytest.approx(1.0)
    assert geometry.polygon_jaccard(a, a + [200, 0]) == 0.0


def test_area_and_centroid():
    sq = np.array(SQUARE, float)
    assert geometry.polygon_area(sq) == 1600
    assert np.allclose(geometry.polygon_centroid(sq), [30, 30])


@pytest.mark.parametrize("points, message", [
    ([[1, 1], [5, 5]], "at least 3"),
    ([[1, 1], [5, 5], [9, 9]], "zero area"),
    ([[10, 10], [60, 50], [60, 10], [10, 40]], "self-intersecting"),
    ([[10, 10], [500, 10], [10, 50]], "outside"),
    ([[10, 10], [float("nan"), 10], [10, 50]], "non-finite"),
    ("not a polygon", "list of"),
    ([[1, 2, 3]], "list of"),
])
def test_bad_polygons_are_refused_with_the_reason(points, message):
    with pytest.raises(geometry.PolygonError, match=message):
        geometry.validate_polygon(points, (100, 100))


def test_duplicate_clicks_are_dropped_and_good_polygon_passes():
    poly = geometry.validate_polygon([[10, 10], [50, 10], [50, 10], [50, 50], [10, 50]], (100, 100))
    assert len(poly) == 4


def test_too_many_vertices_are_refused():
    t = np.linspace(0, 2 * np.pi, 2001)[:-1]
    circle = np.stack([50 + 40 * np.cos(t), 50 + 40 * np.sin(t)], 1)
    with pytest.raises(geometry.PolygonError, match="at most"):
        geometry.validate_polygon(circle, (100, 100), max_vertices=1000)


def test_implausible_warps_are_rejected():
    sq = np.array(SQUARE, float)
    assert geometry.is_plausible_quad_warp(np.eye(3), sq, 3.0)
    mirror = np.diag([-1.0, 1.0, 1.0])
    assert not geometry.is_plausible_quad_warp(mirror, sq, 3.0)
    assert not geometry.is_plausible_quad_warp(np.diag([5.0, 5.0, 1.0]), sq, 3.0)
    fold = np.array([[1, 0, 0], [0, 1, 0], [-0.05, 0, 1.0]])  # line at infinity through the square
    assert not geometry.is_plausible_quad_warp(fold, sq, 3.0)
    assert not geometry.is_plausible_quad_warp(-fold, sq, 3.0)  # the same homography


def test_a_warp_with_its_horizon_between_the_origin_and_the_ac():
    # fitted by RANSAC to the 150 trackers of the real-texture scene real1 (frame 18, processing
    # scale): the AC 1.10x its area, orientation kept, no vertex near the horizon; but the image
    # origin is on the horizon's other side, so h[2, 2] has the other sign than at the AC
    h = np.array([[-6.17557, -3.44843, 2166.3689], [-1.95339, -7.02201, 1943.8132],
                  [-0.00483, -0.00804, 1.0]])
    ac = np.array([[475.8, 353.7], [452.6, 393.8], [420.5, 424.6], [380.5, 413.7], [359.5, 378.7],
                   [375.3, 341.6], [388.1, 321.8], [433.4, 317.1], [462.2, 315.2]])
    moved = geometry.transform_points(h, ac)
    assert 1.0 < geometry.polygon_area(moved) / geometry.polygon_area(ac) < 1.3
    assert np.linalg.norm(moved - ac, axis=1).max() < 40  # a small motion, not a wild warp
    denom = h[2, 0] * ac[:, 0] + h[2, 1] * ac[:, 1] + h[2, 2]
    assert np.all(denom < 0) and h[2, 2] > 0  # the horizon between the origin and every vertex
    # no fold: plausible when a horizon in view is allowed, with either sign of h
    assert geometry.is_plausible_quad_warp(h, ac, 3.0, allow_horizon_in_view=True)
    assert geometry.is_plausible_quad_warp(-h, ac, 3.0, allow_horizon_in_view=True)
    # refused by default (what the tracking step and re-finding use)
    assert not geometry.is_plausible_quad_warp(h, ac, 3.0)
    assert not geometry.is_plausible_quad_warp(-h, ac, 3.0)
    assert geometry.is_plausible_quad_warp(np.eye(3), ac, 3.0)


def test_the_horizon_bound_is_in_ac_sizes_and_does_not_depend_on_where_the_origin_is():
    ac = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]])  # size 100
    # the horizon x = -400: 400 px (4 AC sizes) from the nearest vertex, the origin on the AC's side
    h = np.array([[1.0, 0, 0], [0, 1.0, 0], [1 / 400.0, 0, 1.0]])
    moved = geometry.transform_points(h, ac)
    assert 1 / 3.0 < geometry.polygon_area(moved) / geometry.polygon_area(ac) < 1.0  # the AC is fine
    for shift in (0.0, 350.0, 1000.0):  # the AC and its warp moved across the image together
        t = np.array([[1.0, 0, shift], [0, 1.0, 0], [0, 0, 1.0]])
        h_here, ac_here = t @ h @ np.linalg.inv(t), ac + [shift, 0.0]
        for k, plausible in ((2.0, True), (3.9, True), (4.1, False), (6.0, False)):
            assert geometry.is_plausible_quad_warp(h_here, ac_here, 3.0, allow_horizon_in_view=True,
                                                   min_horizon_distance=k) is plausible, (shift, k)
        assert geometry.is_plausible_quad_warp(-h_here, ac_here, 3.0, allow_horizon_in_view=True,
                                               min_horizon_distance=2.0)
    # the origin-side rule refuses the same warp once the horizon lies between the origin and the AC
    shifted = np.array([[1.0, 0, 1000.0], [0, 1.0, 0], [0, 0, 1.0]])
    assert geometry.is_plausible_quad_warp(h, ac, 3.0)
    assert not geometry.is_plausible_quad_warp(shifted @ h @ np.linalg.inv(shifted), ac + [1000.0, 0.0], 3.0)
    # a bound refuses nothing affine (no horizon)
    assert geometry.is_plausible_quad_warp(np.eye(3), ac, 3.0, allow_horizon_in_view=True, min_horizon_distance=50.0)


def test_presets_carry_the_thesis_values():
    thesis = TrackerConfig.preset("thesis")
    for key, value in THESIS_OVERRIDES.items():
        assert getattr(thesis, key) == value
    realtime = TrackerConfig.preset("realtime")
    assert realtime.mode == "realtime" and realtime.ransac_threshold != 25.0
    # the thesis's shared parameters are the same in both
    for key in ("scale", "clahe_clip_limit", "gamma", "lk_levels", "min_live_fraction",
                "chan_vese_lambda1", "chan_vese_lambda2", "reliability_accept", "reliability_green"):
        assert getattr(thesis, key) == getattr(realtime, key)
    assert (thesis.scale, thesis.lk_window, thesis.lk_levels) == (0.5, 31, 4)
    assert realtime.lk_window == 21


def test_config_from_ros_style_mapping():
    c = TrackerConfig.from_mapping({"mode": "thesis", "scale": 1, "max_trackers": 100})
    assert c.mode == "thesis" and c.scale == 1.0 and isinstance(c.scale, float)
    assert c.detector == "kaze"  # from the preset
    with pytest.raises(ValueError, match="unknown tracker parameter"):
        TrackerConfig.from_mapping({"scal": 0.5})
    with pytest.raises(ValueError, match="must be a int"):
        TrackerConfig.from_mapping({"max_trackers": "many"})
    with pytest.raises(ValueError, match="mode"):
        TrackerConfig.preset("fast")
    with pytest.raises(ValueError):
        TrackerConfig(scale=3.0)
    with pytest.raises(ValueError, match="scene_lk_window must be odd"):
        TrackerConfig(scene_lk_window=10)


def test_a_bow_tie_is_refused_as_self_intersecting_not_zero_area():
    # its two triangles cancel in the signed area (0), which used to be the reason given
    with pytest.raises(geometry.PolygonError, match="self-intersecting"):
        geometry.validate_polygon([[100, 100], [200, 200], [200, 100], [100, 200]], (640, 360))


class _MillionVertices:
    """A million vertices that must not be looked at: reading any of them fails the test."""

    def __len__(self):
        return 1_000_000

    def __getitem__(self, index):
        raise AssertionError("a vertex was read before the length was checked")

    def __iter__(self):
        raise AssertionError("the vertices were read before the length was checked")


def test_too_many_vertices_are_refused_before_any_vertex_is_read():
    with pytest.raises(geometry.PolygonError, match="1000000 vertices; at most 256"):
        geometry.validate_polygon(_MillionVertices(), (640, 360), max_vertices=256)


def _self_intersecting_pair_by_pair(poly):
    """The reference: every pair of non-adjacent edges through geometry._segments_cross."""
    n = len(poly)
    return any(geometry._segments_cross(poly[i], poly[(i + 1) % n], poly[j], poly[(j + 1) % n])
               for i in range(n) for j in range(i + 2, n) if not (i == 0 and j == n - 1))


def test_self_intersection_agrees_with_the_pair_by_pair_test():
    rng = np.random.default_rng(7)
    verdicts = []
    for trial in range(300):
        n = int(rng.integers(3, 12))
        poly = rng.integers(0, 8, (n, 2)).astype(float)  # a small grid: touching and collinear cases
        if trial % 3 == 0:  # and star-shaped simple ones
            angles = np.sort(rng.uniform(0, 2 * np.pi, n))
            poly = np.stack([50 + 30 * np.cos(angles), 50 + 30 * np.sin(angles)], 1)
        expected = _self_intersecting_pair_by_pair(poly)
        assert geometry.is_self_intersecting(poly) == expected, poly.tolist()
        verdicts.append(expected)
    assert 30 < sum(verdicts) < 270  # both verdicts were tried


def test_in_view_fraction_is_the_share_of_the_area_inside_the_image():
    square = np.array([[10.0, 10.0], [50.0, 10.0], [50.0, 50.0], [10.0, 50.0]])
    assert geometry.in_view_fraction(square, (100, 80)) == 1.0
    half_out = square + [-30.0, 0.0]  # x from -20 to 20: half of it left of the image
    assert abs(geometry.in_view_fraction(half_out, (100, 80)) - 0.5) < 0.05
    assert geometry.in_view_fraction(square + [200.0, 0.0], (100, 80)) == 0.0
    assert geometry.in_view_fraction(np.array([[-5.0, 5.0], [5.0, 5.0], [15.0, 5.0]]), (100, 80)) == 0.0
    # what the tracking step calls leaving the view
    from softtrack.track import left_the_view
    assert not left_the_view(half_out, (100, 80), 0.4) and left_the_view(half_out, (100, 80), 0.6)
    assert left_the_view(square + [200.0, 0.0], (100, 80), 0.0)
