"""Communication graphs: the named topologies, edge lists, neighbour tables and leader paths.

The invalid graphs (Assumption 3 violations and malformed input) are in ``test_bad_input.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

from platoon_env.graph import TOPOLOGIES, CommunicationGraph, random_graph

SIZES = [1, 2, 3, 4, 5, 6, 7, 8, 11]


def expected_edges(name: str, n: int) -> set[tuple[int, int]]:
    """(sender, receiver) of each named topology, written from the table in the docs."""
    if name == "chain":
        return {(i - 1, i) for i in range(1, n + 1)}
    if name == "dag":
        head = {(0, 1), (1, 2), (1, 3), (2, 4), (3, 4)}
        return {(j, i) for j, i in head if i <= n} | {(i - 1, i) for i in range(5, n + 1)}
    if name == "two_predecessor":
        return {(i - 1, i) for i in range(1, n + 1)} | {(i - 2, i) for i in range(2, n + 1)}
    if name == "star":
        return {(0, 1)} | {(1, i) for i in range(2, n + 1)}
    if name == "tree":
        return {(0, 1)} | {(i // 2, i) for i in range(2, n + 1)}
    if name == "leader_broadcast":
        return {(0, i) for i in range(1, n + 1)}
    raise AssertionError(name)


def test_topology_registry():
    assert set(TOPOLOGIES) >= {
        "chain",
        "dag",
        "two_predecessor",
        "star",
        "tree",
        "leader_broadcast",
    }


@pytest.mark.parametrize("name", TOPOLOGIES)
@pytest.mark.parametrize("n", SIZES)
def test_named_topologies(name, n):
    graph = CommunicationGraph.named(name, n)
    edges = {(j, i) for j, i, _ in graph.edges()}
    assert edges == expected_edges(name, n)
    assert graph.n_followers == n and graph.adjacency.shape == (n + 1, n + 1)
    assert np.all(graph.adjacency[0] == 0)  # the leader listens to nobody
    assert all(w == 1.0 for *_, w in graph.edges())
    follower_senders = [[j for j, i in edges if i == r and j > 0] for r in range(1, n + 1)]
    assert graph.in_degree.tolist() == [len(s) for s in follower_senders]
    assert graph.max_in_degree == max(len(s) for s in follower_senders)
    leader = [float((0, i) in edges) for i in range(1, n + 1)]
    assert graph.leader_weight.tolist() == leader
    assert graph.communicated.tolist() == (graph.adjacency > 0).tolist()


def test_two_in_neighbour_dag_and_in_degrees():
    """The assumed DAG (docs/model.md, assumptions): 0->1, 1->2, 1->3, {2,3}->4, 4->5, 5->6
    (vehicle 4 has two neighbours)."""
    graph = CommunicationGraph.named("dag", 6)
    assert sorted((j, i) for j, i, _ in graph.edges()) == sorted(
        [(0, 1), (1, 2), (1, 3), (2, 4), (3, 4), (4, 5), (5, 6)]
    )
    assert graph.in_degree.tolist() == [0, 1, 1, 2, 1, 1]
    assert CommunicationGraph.named("two_predecessor", 6).max_in_degree == 2
    assert CommunicationGraph.named("leader_broadcast", 6).max_in_degree == 0
    assert CommunicationGraph.named("chain", 1).max_in_degree == 0


def test_from_edges_weights_and_communication_flags():
    edges = [(0, 1, 2.0), (1, 2), (0, 3, 0.5), (2, 3, 1.5)]
    graph = CommunicationGraph.from_edges(edges, 3, communicated=[(2, 3)])
    a = np.zeros((4, 4))
    a[1, 0], a[2, 1], a[3, 0], a[3, 2] = 2.0, 1.0, 0.5, 1.5
    assert np.array_equal(graph.adjacency, a)
    # Links from the leader carry r; of the follower links only 2 -> 3 carries u_j.
    comm = np.zeros((4, 4), dtype=bool)
    comm[1, 0] = comm[3, 0] = comm[3, 2] = True
    assert np.array_equal(graph.communicated, comm)
    assert graph == CommunicationGraph(a, comm)
    assert hash(graph) == hash(CommunicationGraph(a, comm))
    assert graph != graph.with_communication(True)
    assert (
        graph.with_communication(False).communicated.tolist()
        == ((a > 0) & (np.arange(4) == 0)).tolist()
    )
    assert "edges=[" in repr(graph)
    assert not graph.adjacency.flags.writeable and not graph.communicated.flags.writeable


def test_adjacency_is_copied():
    a = np.zeros((3, 3))
    a[1, 0] = a[2, 1] = 1.0
    graph = CommunicationGraph(a)
    a[2, 1] = 0.0
    assert graph.adjacency[2, 1] == 1.0


def test_neighbor_table_padding():
    graph = CommunicationGraph.from_edges(
        [(0, 1), (1, 2), (0, 3), (2, 3), (1, 4), (3, 4, 2.5)], 4, communicated=[(1, 4)]
    )
    index, weight, comm = graph.neighbor_table(3)
    assert index.shape == weight.shape == comm.shape == (4, 3)
    # Follower neighbours in increasing index, then padding (index 0, weight 0, not communicated).
    assert index.tolist() == [[0, 0, 0], [1, 0, 0], [2, 0, 0], [1, 3, 0]]
    assert weight.tolist() == [[0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 2.5, 0]]
    assert comm.tolist() == [[False] * 3, [False] * 3, [False] * 3, [True, False, False]]
    index, weight, comm = graph.neighbor_table()  # default: max_in_degree slots
    assert index.shape == (4, 2)
    with pytest.raises(ValueError, match=r"2 follower in-neighbours but only 1 observation slot"):
        graph.neighbor_table(1)
    assert CommunicationGraph.named("leader_broadcast", 3).neighbor_table()[0].shape == (3, 0)


@pytest.mark.parametrize(
    "name, n, paths",
    [
        ("chain", 4, [[0, 1, 2, 3, 4]]),
        ("dag", 6, [[0, 1, 2, 4, 5, 6], [0, 1, 3, 4, 5, 6]]),
        ("star", 4, [[0, 1, 2], [0, 1, 3], [0, 1, 4]]),
        ("tree", 5, [[0, 1, 2, 4], [0, 1, 2, 5], [0, 1, 3]]),
        ("leader_broadcast", 3, [[0, 1], [0, 2], [0, 3]]),
        ("two_predecessor", 3, [[0, 1, 2, 3], [0, 1, 3], [0, 2, 3]]),
    ],
)
def test_paths_from_leader(name, n, paths):
    assert sorted(CommunicationGraph.named(name, n).paths_from_leader) == sorted(paths)


@pytest.mark.parametrize("max_in_degree", [1, 2, 3])
def test_random_graphs_satisfy_assumption_3(max_in_degree):
    """Every random draw is built (so validated), with in-degree <= max_in_degree, and each
    follower hears someone of lower index (a spanning tree from the leader)."""
    rng = np.random.default_rng(max_in_degree)
    degrees = set()
    for _ in range(200):
        n = int(rng.integers(1, 12))
        graph = random_graph(rng, n, max_in_degree)
        assert graph.max_in_degree <= max_in_degree
        degrees.add(graph.max_in_degree)
        a = graph.adjacency
        assert np.all(np.triu(a) == 0)  # edges only from lower to higher index: acyclic
        assert np.all(a[1:].sum(axis=1) >= 1)
        for path in graph.paths_from_leader:
            assert path[0] == 0
        reached = {v for path in graph.paths_from_leader for v in path}
        assert reached == set(range(n + 1))
    assert max_in_degree in degrees  # the bound is reached, not just respected
