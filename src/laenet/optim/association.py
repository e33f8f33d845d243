"""Which UAV of a fleet serves each user (docs/fleets.md#fleet-k-uavs-beyond-the-paper), batched over episodes.

Every user is served by one UAV for the whole session, fixed at session start together with ``(r, P)``:

- ``kmeans``: demand-weighted k-means of the users' horizontal positions (weights ``D_n``, the payload in
  bits) into K clusters, each cluster matched to one UAV so that the total horizontal distance from the UAVs'
  starts to their clusters' centroids is least (:func:`scipy.optimize.linear_sum_assignment`).  The seeding
  (weighted k-means++, several restarts, the one of least weighted inertia kept) draws from
  :mod:`laenet.model.streams`, so the result is a pure function of the episode seed.
- ``nearest``: the UAV whose start is nearest (3-D) to the user.
- a list of UAV indices, one per user.

Arrays carry a leading episode dimension k: user positions ``(k, N, 3)``, weights ``(k, N)``, starts
``(k, K, 3)``; the result is ``(k, N)`` int64.
"""

from __future__ import annotations

import numpy as np
import scipy.optimize
import torch

from laenet.model import streams
from laenet.model.scenario import Scenario, User, users_to_arrays
from laenet.model.vlm import VLMProfile

RESTARTS = 4  # k-means++ seedings per episode
MAX_ITERATIONS = 100  # Lloyd iterations per seeding (stops earlier when no label changes)


def _draw(probability: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Index drawn from each row of ``probability`` (k, N), unnormalised, by uniforms ``u`` (k,)."""
    cumulative = np.cumsum(probability, axis=-1)
    return np.minimum((cumulative < (u * cumulative[:, -1])[:, None]).sum(axis=-1), probability.shape[-1] - 1)


def _seeding(points: np.ndarray, weights: np.ndarray, num_clusters: int, u: np.ndarray) -> np.ndarray:
    """Weighted k-means++ centres ``(k, K, 2)``: the first drawn by weight, each next one by weight times the
    squared distance to the nearest centre so far (by weight alone when every point is a centre already)."""
    rows = np.arange(points.shape[0])
    centres = np.empty((points.shape[0], num_clusters, 2))
    centres[:, 0] = points[rows, _draw(weights, u[:, 0])]
    nearest = _squared_distances(points, centres[:, :1])[..., 0]
    for c in range(1, num_clusters):
        score = weights * nearest
        score = np.where((score.sum(axis=-1) > 0)[:, None], score, weights)
        centres[:, c] = points[rows, _draw(score, u[:, c])]
        nearest = np.minimum(nearest, _squared_distances(points, centres[:, c : c + 1])[..., 0])
    return centres


def _squared_distances(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """``|w_n - c_j|^2`` ``(k, N, K)`` of points ``(k, N, 2)`` and centres ``(k, K, 2)``, coordinate by coordinate."""
    dx = points[:, :, None, 0] - centres[:, None, :, 0]
    dy = points[:, :, None, 1] - centres[:, None, :, 1]
    return dx * dx + dy * dy


def _lloyd(points: np.ndarray, weights: np.ndarray, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted Lloyd iterations from ``centres``: (centres, labels, weighted inertia); a cluster that loses
    every point keeps its centre."""
    num_clusters = centres.shape[1]
    labels = np.full(points.shape[:2], -1)
    for _ in range(MAX_ITERATIONS):
        new_labels = _squared_distances(points, centres).argmin(axis=-1)
        if np.array_equal(new_labels, labels):
            break
        labels = new_labels
        member = (labels[..., None] == np.arange(num_clusters)) * weights[..., None]  # (k, N, K)
        mass = member.sum(axis=1)  # (k, K)
        sums = np.matmul(member.transpose(0, 2, 1), points)  # (k, K, 2)
        centres = np.where(mass[..., None] > 0, sums / np.maximum(mass, 1e-300)[..., None], centres)
    sq = _squared_distances(points, centres)
    labels = sq.argmin(axis=-1)
    inertia = (weights * np.take_along_axis(sq, labels[..., None], axis=-1)[..., 0]).sum(axis=-1)
    return centres, labels, inertia


def weighted_kmeans(
    points: np.ndarray, weights: np.ndarray, num_clusters: int, seeds: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Demand-weighted k-means of ``points`` ``(k, N, 2)`` (m) with ``weights`` ``(k, N)`` (any unit, e.g. bit) into
    ``num_clusters`` clusters: centroids ``(k, K, 2)`` (weighted means of their points) and labels ``(k, N)``; the
    best of :data:`RESTARTS` k-means++ seedings drawn from episode ``seeds`` ``(k,)``."""
    points, weights = np.asarray(points, dtype=np.float64), np.asarray(weights, dtype=np.float64)
    k, n = weights.shape
    index = torch.arange(RESTARTS * num_clusters).reshape(1, RESTARTS, num_clusters)
    u = streams.uniform(
        torch.as_tensor(np.asarray(seeds, dtype=np.int64))[:, None, None], streams.ASSOCIATION, index
    ).numpy()
    # every seeding of every episode in one batch of k * RESTARTS rows, episode-major
    rep_points, rep_weights = np.repeat(points, RESTARTS, axis=0), np.repeat(weights, RESTARTS, axis=0)
    seeded = _seeding(rep_points, rep_weights, num_clusters, u.reshape(k * RESTARTS, num_clusters))
    centres, labels, inertia = _lloyd(rep_points, rep_weights, seeded)
    inertia = inertia.reshape(k, RESTARTS)
    best = np.zeros(k, dtype=np.int64)  # the first seeding of least inertia (relative ties kept by the earlier)
    for r in range(1, RESTARTS):
        best = np.where(inertia[:, r] < inertia[np.arange(k), best] * (1.0 - 1e-12), r, best)
    rows = np.arange(k) * RESTARTS + best
    return centres[rows], labels[rows]


def match_clusters(centroids: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """The UAV of each cluster ``(k, K)``: the one-to-one matching of least total horizontal distance from the
    UAV starts ``(k, K, 3)`` to the centroids ``(k, K, 2)``, both in m."""
    cost = np.linalg.norm(centroids[:, :, None, :] - starts[:, None, :, :2], axis=-1)  # (k, cluster, UAV)
    uav_of = np.empty(cost.shape[:2], dtype=np.int64)
    for i in range(cost.shape[0]):
        rows, cols = scipy.optimize.linear_sum_assignment(cost[i])
        uav_of[i, rows] = cols
    return uav_of


def nearest_uav(positions: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """The UAV whose start (``starts`` ``(k, K, 3)``, m) is nearest (3-D) to each user (``positions`` ``(k, N, 3)``, m):
    ``(k, N)``, the lower index on a tie."""
    return np.linalg.norm(positions[:, :, None, :] - starts[:, None, :, :], axis=-1).argmin(axis=-1)


def associate(
    method: str | tuple[int, ...], positions: np.ndarray, weights: np.ndarray, starts: np.ndarray, seeds: np.ndarray
) -> np.ndarray:
    """The serving UAV of every user ``(k, N)`` int64 for ``method`` (``kmeans``, ``nearest`` or a list), from user
    ``positions`` ``(k, N, 3)`` (m), their ``weights`` ``(k, N)`` (bit) and the UAV ``starts`` ``(k, K, 3)`` (m)."""
    k, n = positions.shape[:2]
    num_uavs = starts.shape[1]
    if num_uavs == 1:
        return np.zeros((k, n), dtype=np.int64)
    if isinstance(method, tuple | list):
        return np.broadcast_to(np.asarray(method, dtype=np.int64), (k, n)).copy()
    if method == "nearest":
        return nearest_uav(positions, starts)
    if method != "kmeans":
        raise ValueError(f"unknown association '{method}'")
    centroids, labels = weighted_kmeans(positions[..., :2], weights, num_uavs, seeds)
    uav_of = match_clusters(centroids, starts)
    return np.take_along_axis(uav_of, labels, axis=-1)


def session_association(
    scenario: Scenario,
    profile: VLMProfile,
    queries: np.ndarray,
    min_accuracy: np.ndarray,
    positions: np.ndarray,
    starts: np.ndarray,
    seeds: np.ndarray,
) -> np.ndarray:
    """The scenario's association for k sessions (user fields ``(k, N)``: ``queries`` a count, ``min_accuracy`` a
    fraction, ``positions`` ``(k, N, 3)`` m; fleet ``starts`` ``(k, K, 3)`` m): users weighed by their payload
    ``D_n`` (bit) at ARPO's resolution (the smallest meeting ``A_min``), k-means keyed by
    the episode seed for random layouts and by 0 for fixed ones (a fixed layout has one association)."""
    payload = profile.payload_bits(queries)
    feasible = profile.feasible(min_accuracy)
    demand = np.take_along_axis(payload, feasible.argmax(axis=-1)[..., None], axis=-1)[..., 0]
    layout_seeds = seeds if scenario.layout == "random" else np.zeros_like(seeds)
    return associate(scenario.association, positions, demand, starts, layout_seeds)


def session_serving(scenario: Scenario, users: tuple[User, ...] | list[User], seed: int = 0) -> np.ndarray:
    """The serving UAV of every user ``(N,)`` in the session of episode ``seed`` (:func:`session_association` of
    one session)."""
    arrays = users_to_arrays(users)
    starts = np.asarray([uav.start for uav in scenario.fleet], dtype=np.float64)
    return session_association(
        scenario,
        scenario.profile(),
        arrays.queries[None],
        arrays.min_accuracy[None],
        arrays.position[None],
        starts[None],
        np.array([seed]),
    )[0]


def serving_starts(scenario: Scenario, users: tuple[User, ...] | list[User], seed: int = 0) -> np.ndarray:
    """The start pose (m) of every user's serving UAV ``(N, 3)`` in the session of episode ``seed`` (ARPO's pose)."""
    starts = np.asarray([uav.start for uav in scenario.fleet], dtype=np.float64)
    return starts[session_serving(scenario, users, seed)]
