"""Performance metrics of platoon rollouts, vectorized over runs and vehicles.

Conventions. `time` is a 1-D array of sample times `t_0 < ... < t_{T-1}` [s] (any spacing).
Vector signals have shape `(..., T, N, 2)` (the last axis `[p, v]`), scalar signals
`(..., T, N)`: any leading axes (runs, seeds) are kept, and every metric returns one value per
vehicle, shape `(..., N)`. Integrals use the trapezoidal rule on the samples, except for a
zero-order-hold input given with one sample fewer than `time` (`inputs[k]` held over
`[t_k, t_{k+1})`), whose integral is exact. Norms are Euclidean: `|e| = sqrt(e_p^2 + e_v^2)`
with `e_p` in m and `e_v` in m/s (the state norm of the paper).

Errors. The *tracking error* of follower `i` is `x_i - x_0` (to the leader); the *local
synchronization error* is `e_i = sum_j a_ij (x_i - x_j)` over its in-neighbours (what it sees).
Samples after a run ended (NaN in a [`Trajectory`][platoon_env.recording.Trajectory]) make that
run's metrics NaN; check `diverged` first.

| metric | definition | unit |
|---|---|---|
| IAE | `int |e(t)| dt` | m s (state norm) |
| ISE | `int |e(t)|^2 dt` | m^2 s |
| control energy | `int u(t)^2 dt` | u^2 s |
| peak input | `max_t |u(t)|` | u |
| final error | `max_{t >= t_end - window} |e(t)|` | m |
| settling time | `inf {t : |e(s)| <= band for all s >= t}` | s (inf: never) |
| overshoot | see [`overshoot`][platoon_env.metrics.overshoot] | ratio (0.1 = 10 %) |
| string-stability ratio | `|z_k|_L2 / |z_{k-1}|_L2` along a path | ratio (<= 1: stable) |

"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from platoon_env.graph import CommunicationGraph


def _time(time: np.ndarray) -> np.ndarray:
    t = np.asarray(time, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"time must be a 1-D array of at least 2 samples, got shape {t.shape}")
    if not (np.diff(t) > 0).all():
        raise ValueError("time must be strictly increasing")
    return t


def _check_axis(name: str, values: np.ndarray, t: np.ndarray, axis: int, extra: int = 0) -> None:
    if values.ndim < -axis or values.shape[axis] not in (t.size, t.size - extra):
        raise ValueError(
            f"{name} must have the time axis (length {t.size}) at position {axis}, got shape "
            f"{values.shape}"
        )


def integrate(time: np.ndarray, values: np.ndarray, axis: int = -2) -> np.ndarray:
    """`int values dt` over the time axis by the trapezoidal rule.

    With one sample fewer than `time` on that axis the values are taken as held over each
    interval (zero-order hold) and the rectangle sum `sum_k values[k] (t_{k+1} - t_k)` is
    returned instead (exact for held signals).
    """
    t = _time(time)
    values = np.asarray(values, dtype=float)
    _check_axis("values", values, t, axis, extra=1)
    v = np.moveaxis(values, axis, -1)
    dt = np.diff(t)
    if v.shape[-1] == t.size - 1:
        return v @ dt
    return (0.5 * (v[..., 1:] + v[..., :-1])) @ dt


def error_norm(error: np.ndarray) -> np.ndarray:
    """`|e|` over the last (component) axis: (..., T, N, 2) -> (..., T, N)."""
    error = np.asarray(error, dtype=float)
    return np.sqrt(np.einsum("...c,...c->...", error, error))


def iae(time: np.ndarray, error: np.ndarray) -> np.ndarray:
    """Integrated absolute error `int_0^T |e(t)| dt` per vehicle, (..., T, N, 2) -> (..., N)."""
    return integrate(time, error_norm(error), axis=-2)


def tracking_iae(time: np.ndarray, states: np.ndarray) -> float:
    """The platoon's tracking IAE, the benchmark's raw tracking metric: the mean over its
    followers of `int |x_i(t) - x_0(t)| dt` over `time`, from `states` (T, N+1, 2) (leader
    first; the followers of the platoon only). The one definition: the scores, the tables and
    the learning curves all use it."""
    x = np.asarray(states, dtype=float)
    return float(np.mean(iae(time, x[..., 1:, :] - x[..., :1, :])))


def ise(time: np.ndarray, error: np.ndarray) -> np.ndarray:
    """Integrated squared error `int_0^T |e(t)|^2 dt` per vehicle, (..., T, N, 2) -> (..., N)."""
    error = np.asarray(error, dtype=float)
    return integrate(time, np.einsum("...c,...c->...", error, error), axis=-2)


def control_energy(time: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """`int_0^T u(t)^2 dt` per vehicle from inputs (..., T, N) or held inputs (..., T-1, N)."""
    u = np.asarray(inputs, dtype=float)
    return integrate(time, u * u, axis=-2)


def peak(values: np.ndarray, axis: int = -2) -> np.ndarray:
    """`max_t |values|` over the time axis (default -2: (..., T, N) -> (..., N))."""
    return np.max(np.abs(np.asarray(values, dtype=float)), axis=axis)


def final_error(time: np.ndarray, error: np.ndarray, window: float = 5.0) -> np.ndarray:
    """`max |e(t)|` over the last `window` seconds, (..., T, N, 2) -> (..., N)."""
    t = _time(time)
    norm = error_norm(error)
    _check_axis("error", norm, t, -2)
    return norm[..., t >= t[-1] - window - 1e-12, :].max(axis=-2)


def settling_time(
    time: np.ndarray,
    error: np.ndarray,
    tol: float | None = None,
    rel_tol: float = 0.02,
) -> np.ndarray:
    """First time after which `|e(t)|` stays within a band, per vehicle.

    `band = tol` if given, else `rel_tol * max_t |e(t)|` (the 2 % criterion of the peak
    error). Returns `t_s = min {t_k : |e(t_j)| <= band for every j >= k}` (the first sample,
    0, if the error never leaves the band), or `inf` when the last sample is outside the band.
    `error` is (..., T, N, 2) (norm taken) or (..., T, N).
    """
    t = _time(time)
    error = np.asarray(error, dtype=float)
    norm = error_norm(error) if error.ndim >= 3 and error.shape[-1] == 2 else np.abs(error)
    _check_axis("error", norm, t, -2)
    band = tol if tol is not None else rel_tol * norm.max(axis=-2, keepdims=True)
    outside = norm > band  # (..., T, N)
    # Index of the last sample outside the band (-1 if none).
    last_out = t.size - 1 - np.argmax(outside[..., ::-1, :], axis=-2)
    last_out = np.where(outside.any(axis=-2), last_out, -1)
    settled = np.where(last_out + 1 < t.size, t[np.clip(last_out + 1, 0, t.size - 1)], np.inf)
    return np.where(np.isnan(norm).any(axis=-2), np.nan, settled)


def overshoot(error: np.ndarray) -> np.ndarray:
    """Overshoot of a scalar error signal through zero, relative to its peak, per vehicle.

    For `e` of shape (..., T, N) (e.g. the position tracking error `p_i - p_0`): with
    `t*` the time of the peak `|e|` and `s = sign e(t*)`,

    ```text
    OS = max(0, max_{t >= t*} -s e(t)) / |e(t*)|,
    ```

    how far the error swings past zero after its peak, as a fraction of the peak (0: no
    overshoot, 0.2: 20 %). This is defined for any initial condition, including `e(0) = 0`;
    for a step response measured against its final value it is the classic overshoot.
    """
    e = np.asarray(error, dtype=float)
    if e.ndim < 2:
        raise ValueError(f"error must be (..., T, N), got shape {e.shape}")
    k_peak = np.argmax(np.abs(e), axis=-2)  # (..., N)
    e_peak = np.take_along_axis(e, k_peak[..., None, :], axis=-2)[..., 0, :]
    after = np.arange(e.shape[-2])[:, None] >= k_peak[..., None, :]
    swing = np.where(after, -np.sign(e_peak)[..., None, :] * e, -np.inf).max(axis=-2)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(np.abs(e_peak) > 0, np.maximum(swing, 0.0) / np.abs(e_peak), 0.0)


def string_stability(
    time: np.ndarray,
    states: np.ndarray,
    graph: CommunicationGraph,
    component: str = "position",
) -> dict[tuple[int, ...], np.ndarray]:
    """L2 string-stability ratios along every path `0 -> i_1 -> ... -> i_k` of the graph.

    For consecutive vehicles of a path the spacing error is `z_m = x_{i_m} - x_{i_{m-1}}`
    (`m = 1..k`, `i_0 = 0` the leader) and its L2 norm `|z_m|_L2 = sqrt(int |z_m|^2 dt)`
    (position only, or the full state with `component="state"`). The ratios

    ```text
    gamma_m = |z_m|_L2 / |z_{m-1}|_L2,    m = 2..k,
    ```

    say how a disturbance grows along the path (`<= 1` for every `m`: L2 string stable).

    Parameters
    ----------
    time : ndarray, shape (T,)
    states : ndarray, shape (..., T, N+1, 2)
        Leader at index 0.
    graph : CommunicationGraph
        Its [`paths_from_leader`][platoon_env.graph.CommunicationGraph.paths_from_leader] are used.
    component : "position" or "state"

    Returns
    -------
    dict
        `{path: ratios}` with `ratios` of shape (..., k - 1) (empty for one-hop paths).
    """
    if component not in ("position", "state"):
        raise ValueError(f'component must be "position" or "state", got {component!r}')
    t = _time(time)
    x = np.asarray(states, dtype=float)
    if x.ndim < 3 or x.shape[-3] != t.size or x.shape[-2] != graph.n_followers + 1:
        raise ValueError(
            f"states must be (..., T={t.size}, N+1={graph.n_followers + 1}, 2), got {x.shape}"
        )
    out = {}
    for path in graph.paths_from_leader:
        path = tuple(int(k) for k in path)
        z = x[..., path[1:], :] - x[..., path[:-1], :]  # (..., T, k, 2)
        sq = z[..., 0] ** 2 if component == "position" else np.einsum("...c,...c->...", z, z)
        l2 = np.sqrt(integrate(t, sq, axis=-2))  # (..., k)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[path] = l2[..., 1:] / l2[..., :-1]
    return out


def max_string_ratio(ratios: dict[tuple[int, ...], np.ndarray]) -> np.ndarray:
    """The largest ratio over every path (NaN where no path has two followers), shape (...)."""
    parts = [r for r in ratios.values() if r.shape[-1]]
    if not parts:
        return np.array(np.nan)
    return np.max(np.concatenate(parts, axis=-1), axis=-1)


def _string_ratio_per_vehicle(
    t: np.ndarray, x: np.ndarray, graph: CommunicationGraph
) -> np.ndarray:
    """Per follower `i`, the largest ratio of
    [`string_stability`][platoon_env.metrics.string_stability] ending at `i`, over every path:
    `max |x_i - x_j|_L2 / |x_j - x_k|_L2` over the two-edge paths `k -> j -> i` (`j` a follower).
    Every such pair of edges lies on a path from the leader (the graph has a spanning tree rooted at
    it), so this is the same as going through every path, without enumerating them (their number
    grows exponentially with the platoon on a DAG)."""
    a = graph.adjacency
    receivers, senders = np.nonzero(a)
    z = x[..., receivers, 0] - x[..., senders, 0]  # position spacing of every edge (..., T, E)
    l2 = np.sqrt(integrate(t, z * z, axis=-2))  # (..., E)
    out = np.full((*x.shape[:-3], graph.n_followers), np.nan)
    for e, (i, j) in enumerate(zip(receivers, senders)):
        upstream = np.flatnonzero(receivers == j)  # edges k -> j (none for the leader)
        if upstream.size == 0:
            continue
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = np.max(l2[..., e : e + 1] / l2[..., upstream], axis=-1)
        out[..., i - 1] = np.fmax(out[..., i - 1], ratio)
    return out


@dataclass
class RolloutMetrics:
    """Per-vehicle metrics of one or more rollouts; every field has shape (..., N).

    Attributes
    ----------
    tracking_iae : ndarray
        IAE of the tracking error `x_i - x_0`.
    tracking_ise : ndarray
        ISE of the tracking error.
    sync_iae : ndarray
        IAE of the local synchronization error `e_i`.
    sync_ise : ndarray
        ISE of `e_i`.
    control_energy : ndarray
        `int u^2 dt`.
    peak_input : ndarray
        `max |u|`.
    final_error : ndarray
        `max |x_i - x_0|` over the last `window` seconds.
    settling_time : ndarray
        Of `|x_i - x_0|` (see [`settling_time`][platoon_env.metrics.settling_time]).
    overshoot : ndarray
        Of the position tracking error `p_i - p_0` (see
        [`overshoot`][platoon_env.metrics.overshoot]).
    string_ratio : ndarray
        Largest L2 ratio over the paths through the vehicle (NaN for a vehicle that is first on
        each of its paths), from [`string_stability`][platoon_env.metrics.string_stability].
    """

    tracking_iae: np.ndarray
    tracking_ise: np.ndarray
    sync_iae: np.ndarray
    sync_ise: np.ndarray
    control_energy: np.ndarray
    peak_input: np.ndarray
    final_error: np.ndarray
    settling_time: np.ndarray
    overshoot: np.ndarray
    string_ratio: np.ndarray

    def as_dict(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def compute_metrics(
    time: np.ndarray,
    states: np.ndarray,
    inputs: np.ndarray,
    graph: CommunicationGraph | None = None,
    sync_error: np.ndarray | None = None,
    window: float = 5.0,
    settle_tol: float | None = None,
    settle_rel_tol: float = 0.02,
) -> RolloutMetrics:
    """Every metric of [`RolloutMetrics`][platoon_env.metrics.RolloutMetrics] from a rollout.

    Parameters
    ----------
    time : ndarray, shape (T,)
    states : ndarray, shape (..., T, N+1, 2)
        Leader at index 0; the tracking error is `states[..., 1:, :] - states[..., :1, :]`.
    inputs : ndarray, shape (..., T, N) or held (..., T-1, N)
    graph : CommunicationGraph or None
        For the synchronization error (if `sync_error` is not given) and string stability.
    sync_error : ndarray or None, shape (..., T, N, 2)
    window : float
        Seconds at the end for `RolloutMetrics.final_error`.
    settle_tol : float or None
        Absolute band of [`settling_time`][platoon_env.metrics.settling_time] (its `tol`).
    settle_rel_tol : float
        Band relative to the peak error, where `settle_tol` is None (its `rel_tol`).
    """
    t = _time(time)
    x = np.asarray(states, dtype=float)
    n = x.shape[-2] - 1
    tracking = x[..., 1:, :] - x[..., :1, :]
    if sync_error is None:
        if graph is None:
            raise ValueError("compute_metrics needs graph= or sync_error=")
        a = graph.adjacency[1:]
        sync_error = a.sum(axis=1)[:, None] * x[..., 1:, :] - np.einsum("ij,...jc->...ic", a, x)
    string = np.full((*x.shape[:-3], n), np.nan)
    if graph is not None:
        string = _string_ratio_per_vehicle(t, x, graph)
    return RolloutMetrics(
        tracking_iae=iae(t, tracking),
        tracking_ise=ise(t, tracking),
        sync_iae=iae(t, sync_error),
        sync_ise=ise(t, sync_error),
        control_energy=control_energy(t, inputs),
        peak_input=peak(inputs),
        final_error=final_error(t, tracking, window),
        settling_time=settling_time(t, tracking, settle_tol, settle_rel_tol),
        overshoot=overshoot(tracking[..., 0]),
        string_ratio=string,
    )


def format_table(
    metrics: RolloutMetrics | dict[str, np.ndarray],
    names: list[str] | None = None,
    columns: list[str] | None = None,
) -> str:
    """A text table, one row per vehicle, of metrics of a single run (fields of shape (N,))."""
    values = metrics.as_dict() if isinstance(metrics, RolloutMetrics) else dict(metrics)
    columns = list(values) if columns is None else columns
    n = np.shape(values[columns[0]])[-1]
    names = names or [f"vehicle {i}" for i in range(1, n + 1)]
    width = max(12, *(len(c) for c in columns))
    head = f"{'':12s}" + "".join(f"{c:>{width + 2}s}" for c in columns)
    rows = [head]
    for i, name in enumerate(names):
        cells = "".join(f"{float(np.asarray(values[c])[..., i]):>{width + 2}.4g}" for c in columns)
        rows.append(f"{name:12s}" + cells)
    return "\n".join(rows)
