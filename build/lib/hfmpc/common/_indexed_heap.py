"""An indexed binary min-heap of flat voxel indices for the numba graph searches (the Dijkstra field, Adapted IPC's
A*): `heap[:size]` holds nodes, `where[node]` its slot, ordered by `key[node]` with ties broken by the lower index
(deterministic). Private and flat: the searches that use it validate their inputs."""
from __future__ import annotations

from numba import njit


@njit(cache=True)
def _before(cost, a, b):
    """Heap order: lower cost first, then lower flat index (deterministic ties)."""
    return cost[a] < cost[b] or (cost[a] == cost[b] and a < b)


@njit(cache=True)
def _sift_up(heap, where, cost, k):
    node = heap[k]
    while k > 0:
        parent = (k - 1) >> 1
        if not _before(cost, node, heap[parent]):
            break
        heap[k] = heap[parent]
        where[heap[k]] = k
        k = parent
    heap[k] = node
    where[node] = k


@njit(cache=True)
def _sift_down(heap, where, cost, k, size):
    node = heap[k]
    while True:
        child = 2 * k + 1
        if child >= size:
            break
        if child + 1 < size and _before(cost, heap[child + 1], heap[child]):
            child += 1
        if not _before(cost, heap[child], node):
            break
        heap[k] = heap[child]
        where[heap[k]] = k
        k = child
    heap[k] = node
    where[node] = k


@njit(cache=True)
def _place(heap, where, key, node, k):
    """Put `node` in slot `k` (the end of the heap, or its own slot after its key decreased) and sift it up."""
    heap[k] = node
    where[node] = k
    _sift_up(heap, where, key, k)
