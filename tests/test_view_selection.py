"""View selection: the colmap2mvsnet pair score on hand-made camera configurations."""

from __future__ import annotations

import math

import numpy as np
import pytest

import mvs.view_selection as view_selection
from mvs.errors import ConfigError, ShapeError
from mvs.io.cams import Camera
from mvs.synth.cameras import intrinsics, look_at
from mvs.view_selection import pair_score_matrix, pair_scores, visibility


def _camera(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), size=(64, 48)) -> Camera:
    return Camera(K=intrinsics(*size, 50.0), cam_T_world=look_at(eye, target, up), depth_min=0.1, depth_max=100.0)


def _ring(angles_deg: dict[int, float], radius: float = 10.0) -> dict[int, Camera]:
    """Cameras on a horizontal circle around the origin, each looking at it."""
    return {
        vid: _camera((radius * math.cos(math.radians(a)), radius * math.sin(math.radians(a)), 0.0))
        for vid, a in angles_deg.items()
    }


def _g(theta: float, theta0: float = 5.0, s1: float = 1.0, s2: float = 10.0) -> float:
    sigma = s1 if theta <= theta0 else s2
    return math.exp(-((theta - theta0) ** 2) / (2 * sigma**2))


def test_hand_computed_scores_prefer_five_degrees():
    cams = _ring({10: 0.0, 11: 1.0, 15: 5.0, 40: 30.0})
    point = np.zeros((1, 3))
    pairs = pair_scores(cams, point, image_sizes={v: (64, 48) for v in cams})
    assert [s for s, _ in pairs[10]] == [15, 40, 11]  # 5 deg best, then 30 deg, 1 deg (no parallax) last
    expected = {(10, 15): _g(5), (10, 40): _g(30), (10, 11): _g(1), (11, 15): _g(4), (11, 40): _g(29),
                (15, 40): _g(25)}
    for (a, b), value in expected.items():
        assert dict(pairs[a])[b] == pytest.approx(value, rel=1e-9)
        assert dict(pairs[b])[a] == pytest.approx(value, rel=1e-9)
    assert dict(pairs[10])[15] == pytest.approx(1.0)
    assert dict(pairs[10])[11] == pytest.approx(math.exp(-8.0))
    # Each shared point adds its term: three copies of the point triple every score.
    tripled = pair_scores(cams, np.zeros((3, 3)))
    assert dict(tripled[11])[40] == pytest.approx(3 * _g(29), rel=1e-9)
    # Other parameters move the preference: with theta0 = 1 deg the 1-deg neighbour wins.
    assert pair_scores(cams, point, theta0_deg=1.0)[10][0] == (11, pytest.approx(1.0))


def test_scores_are_symmetric_and_match_a_brute_force_sum():
    rng = np.random.default_rng(3)
    eyes = rng.normal(size=(6, 3)) * 4 + [0.0, 0.0, 8.0]
    cams = {i * 2: _camera(e, target=rng.normal(size=3) * 0.5) for i, e in enumerate(eyes)}
    points = rng.normal(size=(300, 3))
    ids, scores, shared = pair_score_matrix(cams, points)
    assert ids == sorted(cams)
    np.testing.assert_array_equal(scores, scores.T)
    np.testing.assert_array_equal(shared, shared.T)
    assert np.all(np.diag(scores) == 0)
    vis = visibility(cams, points)
    for a, i in enumerate(ids):
        for b, j in enumerate(ids):
            if a >= b:
                continue
            total = 0.0
            for n in np.nonzero(vis[i] & vis[j])[0]:
                ra, rb = cams[i].center - points[n], cams[j].center - points[n]
                cos = ra @ rb / (np.linalg.norm(ra) * np.linalg.norm(rb))
                total += _g(math.degrees(math.acos(np.clip(cos, -1, 1))))
            assert scores[a, b] == pytest.approx(total, rel=1e-9, abs=1e-300)
    pairs = pair_scores(cams, points, num_src=3)
    for ref, sources in pairs.items():
        assert len(sources) <= 3 and ref not in [s for s, _ in sources]
        for src, score in sources:
            assert dict(pair_scores(cams, points)[src])[ref] == pytest.approx(score)


def test_views_without_shared_points_score_zero():
    front = _camera((0.0, 0.0, 0.0), target=(10.0, 0.0, 0.0))
    back = _camera((0.0, 0.0, 0.0), target=(-10.0, 0.0, 0.0))
    side = _camera((0.0, 0.0, 30.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
    cams = {0: front, 1: back, 2: side}
    points = np.array([[10.0, 0.0, 0.0], [10.0, 0.5, 0.2], [-10.0, 0.0, 0.0], [-10.0, -0.3, 0.1]])
    ids, scores, shared = pair_score_matrix(cams, points)
    assert scores[0, 1] == 0.0 and shared[0, 1] == 0  # one looks away from what the other sees
    pairs = pair_scores(cams, points)
    assert [s for s, _ in pairs[0]] == [2] and [s for s, _ in pairs[1]] == [2]
    # An explicit visibility (e.g. SfM tracks or a depth test) overrides the frustum test.
    visible = {0: np.array([True, True, False, False]), 1: np.zeros(4, bool), 2: np.array([False, True, True, True])}
    pairs = pair_scores(cams, points, visible)
    assert pairs[1] == [] and [s for s, _ in pairs[0]] == [2] and shared[0, 2] == 2
    assert pair_score_matrix(cams, points, visible)[2][0, 2] == 1


def test_points_behind_or_outside_do_not_count():
    cams = _ring({0: 0.0, 1: 5.0})
    behind = np.array([[20.0, 0.0, 0.0]])  # behind both cameras
    outside = np.array([[0.0, 0.0, 9.0]])  # far above the 50-degree frustum
    assert pair_scores(cams, np.concatenate([behind, outside])) == {0: [], 1: []}
    vis = visibility(cams, np.zeros((1, 3)), image_sizes={0: (1, 1), 1: (64, 48)})
    assert not vis[0][0] and vis[1][0]  # a 1x1 image cannot hold the principal point at (31.5, 23.5)


def test_chunked_accumulation_gives_the_same_scores(monkeypatch):
    rng = np.random.default_rng(8)
    cams = _ring({i: a for i, a in enumerate(rng.uniform(0, 60, 5))})
    points = rng.normal(size=(200, 3))
    reference = pair_score_matrix(cams, points)[1]
    monkeypatch.setattr(view_selection, "_CHUNK_ELEMENTS", 7)
    np.testing.assert_allclose(pair_score_matrix(cams, points)[1], reference, rtol=1e-12)


def test_bad_arguments_are_refused():
    cams = _ring({0: 0.0, 1: 5.0})
    with pytest.raises(ShapeError, match="points"):
        pair_scores(cams, np.zeros((4, 2)))
    with pytest.raises(ShapeError, match=r"visible\[1\]"):
        pair_scores(cams, np.zeros((4, 3)), {0: np.ones(4, bool), 1: np.ones(3, bool)})
    with pytest.raises(ConfigError, match="view"):
        pair_scores(cams, np.zeros((4, 3)), {0: np.ones(4, bool)})
    with pytest.raises(ConfigError, match="sigma"):
        pair_scores(cams, np.zeros((4, 3)), sigma1=0.0)
    with pytest.raises(ConfigError, match="num_src"):
        pair_scores(cams, np.zeros((4, 3)), num_src=0)
    with pytest.raises(ConfigError, match="no cameras"):
        pair_scores({}, np.zeros((4, 3)))
