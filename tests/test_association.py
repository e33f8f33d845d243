"""Fleet association (laenet.optim.association): hand-computed cases, brute-force references, determinism."""

from __future__ import annotations

import itertools

import numpy as np

from laenet.optim.association import associate, match_clusters, nearest_uav, weighted_kmeans


def _inertia(points: np.ndarray, weights: np.ndarray, labels: np.ndarray, clusters: int) -> float:
    total = 0.0
    for c in range(clusters):
        m = labels == c
        if m.any():
            centre = (weights[m, None] * points[m]).sum(0) / weights[m].sum()
            total += float((weights[m] * ((points[m] - centre) ** 2).sum(1)).sum())
    return total


def _brute_force_inertia(points: np.ndarray, weights: np.ndarray, clusters: int) -> float:
    return min(
        _inertia(points, weights, np.array(lab), clusters)
        for lab in itertools.product(range(clusters), repeat=len(points))
    )


def test_two_obvious_clusters_go_to_the_nearer_starts() -> None:
    users = np.array([[[-400, 0, 0], [-300, 0, 0], [300, 0, 0], [400, 0, 0]]], dtype=float)
    starts = np.array([[[500, -500, 150], [-500, -500, 150]]], dtype=float)  # UAV 0 in the east
    serving = associate("kmeans", users, np.ones((1, 4)), starts, np.array([7]))
    assert serving.tolist() == [[1, 1, 0, 0]]
    assert serving.dtype == np.int64


def test_centroids_are_demand_weighted_means() -> None:
    points = np.array([[[0, 0], [100, 0], [10000, 0], [10000, 300]]], dtype=float)
    weights = np.array([[3.0, 1.0, 1.0, 2.0]])
    centroids, labels = weighted_kmeans(points, weights, 2, np.array([0]))
    near = labels[0, 0]
    assert labels[0].tolist() == [near, near, 1 - near, 1 - near]
    np.testing.assert_allclose(centroids[0, near], [25.0, 0.0])  # (3 * 0 + 1 * 100) / 4
    np.testing.assert_allclose(centroids[0, 1 - near], [10000.0, 200.0])  # (1 * 0 + 2 * 300) / 3


def test_nearest_and_explicit_lists() -> None:
    users = np.array([[[0, 0, 0], [90, 0, 0], [-10, 0, 0]]], dtype=float)
    starts = np.array([[[100, 0, 100], [-100, 0, 100]]], dtype=float)
    assert nearest_uav(users, starts).tolist() == [[0, 0, 1]]  # user 0 is equally far: the lower index
    assert associate("nearest", users, np.ones((1, 3)), starts, np.zeros(1)).tolist() == [[0, 0, 1]]
    assert (
        associate((1, 1, 0), np.repeat(users, 2, 0), np.ones((2, 3)), np.repeat(starts, 2, 0), np.arange(2)).tolist()
        == [[1, 1, 0]] * 2
    )
    single = associate("kmeans", users, np.ones((1, 3)), starts[:, :1], np.zeros(1))
    assert single.tolist() == [[0, 0, 0]]


def test_matching_is_the_least_total_distance_by_brute_force() -> None:
    rng = np.random.default_rng(3)
    for clusters in (2, 3, 4):
        centroids = rng.uniform(-1000, 1000, (30, clusters, 2))
        starts = np.concatenate([rng.uniform(-1000, 1000, (30, clusters, 2)), np.full((30, clusters, 1), 150.0)], -1)
        uav_of = match_clusters(centroids, starts)
        for i in range(30):
            cost = np.linalg.norm(centroids[i, :, None] - starts[i, None, :, :2], axis=-1)
            best = min(
                sum(cost[c, perm[c]] for c in range(clusters)) for perm in itertools.permutations(range(clusters))
            )
            assert sorted(uav_of[i].tolist()) == list(range(clusters))
            np.testing.assert_allclose(sum(cost[c, uav_of[i, c]] for c in range(clusters)), best, rtol=1e-12)


def test_kmeans_finds_the_brute_force_optimum_of_separated_groups_and_is_a_lloyd_fixed_point() -> None:
    rng = np.random.default_rng(5)
    for clusters, n in ((2, 7), (3, 6)):
        grid = np.array([[-1000.0, -1000.0], [1000.0, -1000.0], [0.0, 1000.0]])[:clusters]
        centres = grid + rng.uniform(-100, 100, (40, clusters, 2))  # groups >= 1800 m apart, spread 120 m
        group = rng.integers(0, clusters, (40, n))
        group[:, :clusters] = np.arange(clusters)  # every group has a user
        points = np.take_along_axis(centres, group[..., None], axis=1) + rng.normal(0, 120, (40, n, 2))
        weights = rng.choice([8 * 3 * 1024.0**2 * 2, 8 * 3 * 768.0**2], (40, n))
        centroids, labels = weighted_kmeans(points, weights, clusters, np.arange(40))
        for i in range(40):
            ours = _inertia(points[i], weights[i], labels[i], clusters)
            assert ours <= _brute_force_inertia(points[i], weights[i], clusters) * (1 + 1e-9)
            sq = ((points[i, :, None] - centroids[i, None]) ** 2).sum(-1)
            assert (labels[i] == sq.argmin(-1)).all()  # each user in the cluster of its nearest centroid
            for c in set(labels[i].tolist()):
                m = labels[i] == c
                np.testing.assert_allclose(
                    centroids[i, c],
                    (weights[i, m, None] * points[i, m]).sum(0) / weights[i, m].sum(),
                    rtol=1e-9,
                    atol=1e-6,
                )


def test_deterministic_per_episode_seed_and_independent_of_the_batch() -> None:
    rng = np.random.default_rng(11)
    users = np.concatenate([rng.uniform(-1000, 1000, (16, 12, 2)), np.zeros((16, 12, 1))], -1)
    weights = rng.choice([1.0, 2.0], (16, 12))
    starts = np.broadcast_to(
        np.array([[-1000, -1000, 150], [1000, -1000, 150], [1000, 1000, 150], [-1000, 1000, 150]], dtype=float),
        (16, 4, 3),
    )
    seeds = np.arange(100, 116)
    batched = associate("kmeans", users, weights, starts, seeds)
    again = associate("kmeans", users, weights, starts, seeds)
    assert (batched == again).all()
    for i in (0, 5, 15):
        alone = associate("kmeans", users[i : i + 1], weights[i : i + 1], starts[i : i + 1], seeds[i : i + 1])
        assert (alone[0] == batched[i]).all()
    assert ((batched >= 0) & (batched < 4)).all()
