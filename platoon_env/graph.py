"""Directed communication graphs of a platoon (leader = node 0, followers = 1..N).

Convention (paper, Notation): `adjacency[i, j] = a_ij > 0` iff follower `i` receives the
state of node `j` (edge `j -> i`). Row 0 is the leader's and is empty: the leader is the
reference model and listens to nobody.

Assumption 3 of the paper (acyclic, with a spanning tree rooted at the leader) is checked when a
graph is built; a violation is a `ValueError` that names the offending vehicles or edge.

Each link also says whether the sender's input `u_j` is communicated over it
(`communicated[i, j]`). Links from the leader carry the reference `r` (the leader's input),
which the leader-connected agent always knows (Proposition 1 of the paper).

Named topologies (`N` followers):

| name | edges |
|---|---|
| `chain` | predecessor following: `i-1 -> i` (the default; docs/model.md) |
| `dag` | `0->1, 1->2, 1->3, {2,3}->4`, then `i-1 -> i` (docs/model.md) |
| `two_predecessor` | `{i-2, i-1} -> i` (vehicle 2 hears the leader and vehicle 1) |
| `star` | `0 -> 1` and `1 -> i` for every other follower |
| `tree` | binary tree: `0 -> 1` and `i // 2 -> i` |
| `leader_broadcast` | `0 -> i` for every follower |
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Sequence
from functools import cached_property

import numpy as np

MAX_GRAPH_FOLLOWERS = 512
"""Largest platoon a graph may describe (the scenarios' limit too)."""
MAX_WEIGHT = 1e6
"""Largest link weight: observations (float32) hold the errors it weighs."""

TOPOLOGIES = ("chain", "dag", "two_predecessor", "star", "tree", "leader_broadcast")
"""The named topologies of [`CommunicationGraph.named`][platoon_env.graph.CommunicationGraph.named]
(their edges: the table above)."""


def _named_edges(name: str, n_followers: int) -> list[tuple[int, int]]:
    """Edges `(sender, receiver)` of a named topology."""
    n = n_followers
    if name == "chain":
        return [(i - 1, i) for i in range(1, n + 1)]
    if name == "dag":
        edges = [(0, 1), (1, 2), (1, 3), (2, 4), (3, 4)]
        edges = [(j, i) for j, i in edges if i <= n]
        return edges + [(i - 1, i) for i in range(5, n + 1)]
    if name == "two_predecessor":
        return [(j, i) for i in range(1, n + 1) for j in (i - 2, i - 1) if j >= 0]
    if name == "star":
        return [(0, 1)] + [(1, i) for i in range(2, n + 1)]
    if name == "tree":
        return [(0, 1)] + [(i // 2, i) for i in range(2, n + 1)]
    if name == "leader_broadcast":
        return [(0, i) for i in range(1, n + 1)]
    raise ValueError(f"unknown topology {name!r}; choose one of {list(TOPOLOGIES)}")


class CommunicationGraph:
    """A validated communication graph with per-link input-communication flags.

    Parameters
    ----------
    adjacency : array_like, shape (N+1, N+1)
        Non-negative weights `a_ij` of the edges `j -> i`; node 0 is the leader.
    communicated : bool or array_like of bool, shape (N+1, N+1)
        Whether `u_j` is sent over link `j -> i`. Ignored where there is no edge; links from
        the leader always carry `r`.
    name : str
        A label for reprs and plots.

    Raises
    ------
    ValueError
        Wrong shape, non-finite or negative weight, self-loop, edge into the leader, a cycle, or
        a follower with no path from the leader (Assumption 3).
    """

    def __init__(
        self,
        adjacency: np.typing.ArrayLike,
        communicated: bool | np.typing.ArrayLike = True,
        name: str = "custom",
    ):
        raw = np.asarray(adjacency)
        if raw.dtype.kind not in "fiu":  # no bools, strings or objects for weights
            raise ValueError(
                f"adjacency must be a matrix of real weights, got dtype {raw.dtype} "
                f"({type(adjacency).__name__})"
            )
        a = np.array(raw, dtype=float, copy=True)
        if (
            a.ndim != 2
            or a.shape[0] != a.shape[1]
            or not 2 <= a.shape[0] <= MAX_GRAPH_FOLLOWERS + 1
        ):
            raise ValueError(
                f"adjacency must be a square (N+1, N+1) matrix with N >= 1 followers and the "
                f"leader as node 0, got shape {a.shape}"
            )
        if not np.isfinite(a).all():
            i, j = np.argwhere(~np.isfinite(a))[0]
            raise ValueError(f"adjacency weight of edge {j} -> {i} is not finite: {a[i, j]}")
        if (a < 0).any():
            i, j = np.argwhere(a < 0)[0]
            raise ValueError(
                f"edge {j} -> {i} has negative weight {a[i, j]}; weights must be >= 0 "
                "(0 means no edge)"
            )
        if (a > MAX_WEIGHT).any():
            i, j = np.argwhere(a > MAX_WEIGHT)[0]
            raise ValueError(
                f"edge {j} -> {i} has weight {a[i, j]:g}; weights must be in [0, {MAX_WEIGHT:g}]"
            )
        loops = np.flatnonzero(np.diag(a))
        if loops.size:
            raise ValueError(
                f"self-loop at vehicle(s) {loops.tolist()}: a vehicle cannot be its own "
                "neighbour (set adjacency[i, i] = 0)"
            )
        if a[0].any():
            senders = np.flatnonzero(a[0]).tolist()
            raise ValueError(
                f"edge(s) from vehicle(s) {senders} into the leader (node 0): the leader is the "
                "reference model and has no in-neighbours (row 0 must be zero)"
            )
        comm = _communication_flags(communicated, a.shape)
        comm[:, 0] = True  # the leader's "input" is r, known to its neighbours
        comm &= a > 0
        _check_assumption_3(a)
        a.setflags(write=False)
        comm.setflags(write=False)
        self.adjacency = a
        self.communicated = comm
        self.name = str(name)

    # -- constructors ---------------------------------------------------------------------------
    @classmethod
    def from_edges(
        cls,
        edges: Iterable[Sequence[float]],
        n_followers: int,
        communicated: bool | Iterable[tuple[int, int]] = True,
        name: str = "custom",
    ) -> CommunicationGraph:
        """Build from edges `(sender, receiver)` or `(sender, receiver, weight)`.

        `communicated` is a bool for every link, or the set of `(sender, receiver)` links
        over which the input is sent.
        """
        n_followers = _check_n_followers(n_followers)
        a = np.zeros((n_followers + 1, n_followers + 1))
        for edge in edges:
            if len(edge) not in (2, 3):
                raise ValueError(
                    f"edge {edge!r} must be (sender, receiver) or (sender, receiver, weight)"
                )
            j, i = edge[0], edge[1]
            w = edge[2] if len(edge) == 3 else 1.0
            for node in (j, i):
                if not _is_node(node, n_followers):
                    raise ValueError(
                        f"edge {tuple(edge)!r}: vehicle {node!r} is not in 0..{n_followers} "
                        "(0 is the leader)"
                    )
            if a[int(i), int(j)]:
                raise ValueError(f"edge {int(j)} -> {int(i)} is given twice")
            if isinstance(w, (bool, np.bool_)) or not isinstance(w, numbers.Real) or not w > 0:
                raise ValueError(f"edge {int(j)} -> {int(i)} has weight {w}; weights must be > 0")
            a[int(i), int(j)] = w
        if isinstance(communicated, (bool, np.bool_)):
            comm: bool | np.ndarray = bool(communicated)
        else:
            comm = np.zeros_like(a, dtype=bool)
            for link in communicated:
                if len(link) != 2 or not all(_is_node(k, n_followers) for k in link):
                    raise ValueError(
                        f"communicated link {link!r} must be (sender, receiver) with vehicles in "
                        f"0..{n_followers}"
                    )
                j, i = int(link[0]), int(link[1])
                if not a[i, j]:
                    raise ValueError(f"communicated link {j} -> {i} is not an edge of the graph")
                comm[i, j] = True
        return cls(a, comm, name=name)

    @classmethod
    def named(
        cls, name: str, n_followers: int, communicated: bool | np.typing.ArrayLike = True
    ) -> CommunicationGraph:
        """One of [`TOPOLOGIES`][platoon_env.graph.TOPOLOGIES] for `n_followers` vehicles."""
        n_followers = _check_n_followers(n_followers)
        edges = _named_edges(name, n_followers)
        graph = cls.from_edges(edges, n_followers, True, name=name)
        return cls(graph.adjacency, communicated, name=name)

    # -- derived quantities ---------------------------------------------------------------------
    @property
    def n_followers(self) -> int:
        return self.adjacency.shape[0] - 1

    @cached_property
    def leader_weight(self) -> np.ndarray:
        """`a_i0` for followers `1..N`, shape (N,)."""
        return self.adjacency[1:, 0].copy()

    @cached_property
    def in_degree(self) -> np.ndarray:
        """Number of in-neighbours among followers (leader excluded), shape (N,)."""
        return np.count_nonzero(self.adjacency[1:, 1:], axis=1)

    @property
    def max_in_degree(self) -> int:
        """Largest number of follower in-neighbours (the leader excluded)."""
        return int(self.in_degree.max())

    def neighbor_table(self, slots: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Follower in-neighbours as padded tables for vectorized gathers.

        Returns
        -------
        index : int ndarray, shape (N, slots)
            Node index of each follower neighbour (0 in padded slots; weight 0 there).
        weight : ndarray, shape (N, slots)
            `a_ij` per slot, 0 for padding.
        communicated : bool ndarray, shape (N, slots)
            Whether `u_j` is sent over the link.
        """
        slots = self.max_in_degree if slots is None else int(slots)
        if slots < self.max_in_degree:
            raise ValueError(
                f"graph {self.name!r} has a follower with {self.max_in_degree} follower "
                f"in-neighbours but only {slots} observation slot(s); raise max_in_degree"
            )
        n = self.n_followers
        index = np.zeros((n, max(slots, 0)), dtype=np.intp)
        weight = np.zeros((n, max(slots, 0)))
        comm = np.zeros((n, max(slots, 0)), dtype=bool)
        for i in range(1, n + 1):
            senders = np.flatnonzero(self.adjacency[i, 1:]) + 1
            index[i - 1, : senders.size] = senders
            weight[i - 1, : senders.size] = self.adjacency[i, senders]
            comm[i - 1, : senders.size] = self.communicated[i, senders]
        return index, weight, comm

    @cached_property
    def paths_from_leader(self) -> list[list[int]]:
        """Every maximal directed path `0 -> ... -> leaf` (for string-stability metrics)."""
        children = {
            j: np.flatnonzero(self.adjacency[:, j]).tolist() for j in range(self.n_followers + 1)
        }
        paths: list[list[int]] = []
        stack = [[0]]
        while stack:
            path = stack.pop()
            nxt = children[path[-1]]
            if not nxt:
                paths.append(path)
            for child in reversed(nxt):
                stack.append([*path, child])
        return paths

    def edges(self) -> list[tuple[int, int, float]]:
        """`(sender, receiver, weight)` of every edge."""
        return [
            (int(j), int(i), float(self.adjacency[i, j])) for i, j in np.argwhere(self.adjacency)
        ]

    def with_communication(self, communicated: bool | np.typing.ArrayLike) -> CommunicationGraph:
        """The same edges with other input-communication flags."""
        return CommunicationGraph(self.adjacency, communicated, name=self.name)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CommunicationGraph):
            return NotImplemented
        return np.array_equal(self.adjacency, other.adjacency) and np.array_equal(
            self.communicated, other.communicated
        )

    def __hash__(self) -> int:
        return hash((self.adjacency.tobytes(), self.communicated.tobytes()))

    def __repr__(self) -> str:
        return (
            f"CommunicationGraph(name={self.name!r}, n_followers={self.n_followers}, "
            f"edges={[(j, i) for j, i, _ in self.edges()]})"
        )


def _check_n_followers(n_followers: int) -> int:
    if not _is_node(n_followers, MAX_GRAPH_FOLLOWERS) or n_followers < 1:
        raise ValueError(
            f"n_followers must be an integer in [1, {MAX_GRAPH_FOLLOWERS}], got {n_followers!r}"
        )
    return int(n_followers)


def _is_node(value: object, n_followers: int) -> bool:
    """An integer (or a float of integral value) in `0..n_followers` (no bool, no inf)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        return False
    return math.isfinite(value) and int(value) == value and 0 <= value <= n_followers


def _communication_flags(communicated: object, shape: tuple[int, int]) -> np.ndarray:
    """`communicated` (a bool, or a bool array of the adjacency's shape) as an array."""
    if isinstance(communicated, (bool, np.bool_)):
        return np.full(shape, bool(communicated))
    flags = np.asarray(communicated)
    if flags.dtype != np.bool_ or flags.shape != shape:
        raise ValueError(
            f"communicated must be True/False or a bool array of shape {shape} (the "
            f"adjacency's), got {flags.dtype} of shape {flags.shape}"
        )
    return flags.copy()


def _check_assumption_3(a: np.ndarray) -> None:
    """Acyclic, and every follower reachable from the leader (node 0)."""
    n_nodes = a.shape[0]
    # Kahn's algorithm on the edges j -> i.
    indegree = np.count_nonzero(a, axis=1)
    order: list[int] = []
    ready = [k for k in range(n_nodes) if indegree[k] == 0]
    indegree = indegree.copy()
    while ready:
        j = ready.pop()
        order.append(j)
        for i in np.flatnonzero(a[:, j]):
            indegree[i] -= 1
            if indegree[i] == 0:
                ready.append(int(i))
    if len(order) < n_nodes:
        cycle = _find_cycle(a, set(range(n_nodes)) - set(order))
        raise ValueError(
            "the communication graph has a cycle "
            + " -> ".join(str(k) for k in cycle)
            + "; Assumption 3 needs an acyclic graph"
        )
    reached = {0}
    frontier = [0]
    while frontier:
        j = frontier.pop()
        for i in np.flatnonzero(a[:, j]):
            if int(i) not in reached:
                reached.add(int(i))
                frontier.append(int(i))
    unreachable = sorted(set(range(1, n_nodes)) - reached)
    if unreachable:
        raise ValueError(
            f"follower(s) {unreachable} cannot be reached from the leader (node 0); "
            "Assumption 3 needs a spanning tree rooted at the leader: add an edge into each"
        )


def _find_cycle(a: np.ndarray, candidates: set[int]) -> list[int]:
    """A directed cycle among `candidates` (nodes left over by Kahn's algorithm)."""
    # Every leftover node has a leftover in-neighbour; walk backwards until a node repeats.
    node = min(candidates)
    seen: list[int] = []
    while node not in seen:
        seen.append(node)
        node = next(int(j) for j in np.flatnonzero(a[node]) if int(j) in candidates)
    cycle = seen[seen.index(node) :]
    cycle.reverse()  # walked receiver -> sender; print sender -> receiver
    return [*cycle, cycle[0]]


def random_graph(
    rng: np.random.Generator,
    n_followers: int,
    max_in_degree: int,
    communicated: bool = True,
) -> CommunicationGraph:
    """A random graph satisfying Assumption 3, follower in-degree at most `max_in_degree`.

    Followers are visited in order; follower `i` gets one sender drawn uniformly from
    `{0, ..., i-1}` (which makes a spanning tree rooted at the leader, acyclic because every
    edge points to a larger index) and then up to `max_in_degree - 1` more distinct follower
    senders, each added with probability 1/2.
    """
    a = random_adjacency(rng, n_followers, max_in_degree)
    return CommunicationGraph(a, communicated, name="random")


def random_adjacency(rng: np.random.Generator, n_followers: int, max_in_degree: int) -> np.ndarray:
    """The adjacency matrix (N+1, N+1) of [`random_graph`][platoon_env.graph.random_graph], with the
    same draws from `rng` (for callers that only need the matrix, e.g. the batched env's fast
    sampler)."""
    a = np.zeros((n_followers + 1, n_followers + 1))
    for i in range(1, n_followers + 1):
        first = int(rng.integers(0, i))
        a[i, first] = 1.0
        others = [j for j in range(1, i) if j != first]
        rng.shuffle(others)
        followers_so_far = int(first != 0)
        for j in others:
            if followers_so_far >= max_in_degree:
                break
            if rng.random() < 0.5:
                a[i, j] = 1.0
                followers_so_far += 1
    return a
