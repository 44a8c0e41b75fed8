"""The observation's field table: every field's offset and bound, checked against a known state,
and everything derived from the table (docs, names, split) consistent with it."""

from __future__ import annotations

import numpy as np
import pytest

import platoon_env.observations as observations
from platoon_env import platoon_v0
from platoon_env.observations import FIELDS, SLOT_FIELDS, ObservationLayout, markdown_table


def test_the_docs_table_is_the_field_table() -> None:
    assert markdown_table() in observations.__doc__


def test_layout_sizes_names_and_placements_cover_every_entry_once() -> None:
    for slots in (0, 1, 2, 5):
        layout = ObservationLayout(slots)
        covered = np.zeros(layout.size, dtype=int)
        for where, _ in layout.placements():
            covered[where] += 1
        assert (covered == 1).all()
        assert len(layout.names()) == layout.size == len(set(layout.names()))
        assert ObservationLayout.for_size(layout.size) == layout
    with pytest.raises(ValueError, match="no observation layout has 10 entries"):
        ObservationLayout.for_size(10)
    with pytest.raises(ValueError, match="unknown observation field 'speed'"):
        ObservationLayout(2).index("speed")
    with pytest.raises(ValueError, match="slot field"):
        ObservationLayout(2).index("neighbor_state")
    with pytest.raises(ValueError, match="slot 2 out of range"):
        ObservationLayout(2).slot_index(2, "neighbor_state")


def _expected_fields(env, u: np.ndarray) -> dict[str, np.ndarray]:
    """Every field of every follower, computed here from the true states and the graph (the
    paper-dag platoon: weighted links, two in-neighbours for vehicle 4, inputs communicated)."""
    x = env.vehicle_states()  # (N+1, 2), leader first
    a = env.graph.adjacency
    n = a.shape[0] - 1
    slots = env.layout.slots
    r = env.scenario.reference(np.array([env.time]))[0]
    out = {f.name: [] for f in (*FIELDS, *SLOT_FIELDS)}
    for i in range(1, n + 1):
        senders = [j for j in range(1, n + 1) if a[i, j] > 0]
        e = sum(a[i, j] * (x[i] - x[j]) for j in range(n + 1) if a[i, j] > 0)
        lead = a[i, 0] > 0
        out["own_state"].append(x[i])
        out["own_input"].append(u[i - 1])
        out["sync_error"].append(e)
        out["leader_weight"].append(a[i, 0])
        out["leader_state"].append(x[0] if lead else np.zeros(2))
        out["reference"].append(r if lead else 0.0)
        pad = slots - len(senders)
        out["neighbor_weight"].append([a[i, j] for j in senders] + [0.0] * pad)
        out["neighbor_state"].append([x[j] for j in senders] + [np.zeros(2)] * pad)
        out["input_received"].append([1.0] * len(senders) + [0.0] * pad)
        out["neighbor_input"].append([u[j - 1] for j in senders] + [0.0] * pad)
    return {k: np.asarray(v, dtype=np.float32) for k, v in out.items()}


def test_every_field_sits_at_its_offset_with_its_value() -> None:
    env = platoon_v0.parallel_env(scenario="paper-dag", observation_slots=3)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    layout = env.layout
    for _ in range(5):
        a = rng.uniform(-0.2, 0.2, size=(len(env.agents), 1)).astype(np.float32)
        obs, *_ = env.step(dict(zip(env.agents, a)))
    u = a[:, 0].astype(np.float64) * env.config.u_max
    expected = _expected_fields(env, u)
    stacked = np.stack([obs[agent] for agent in env.agents])
    for f in FIELDS:
        got = stacked[:, layout.index(f.name)]
        np.testing.assert_allclose(got, expected[f.name].reshape(got.shape), rtol=1e-6, atol=1e-6)
    for f in SLOT_FIELDS:
        for k in range(layout.slots):
            got = stacked[:, layout.slot_index(k, f.name)]
            want = expected[f.name][:, k].reshape(got.shape)
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6, err_msg=f"{f.name}[{k}]")
    parts = layout.split(stacked)
    for name, want in expected.items():
        np.testing.assert_allclose(parts[name], want, rtol=1e-6, atol=1e-6, err_msg=name)


def test_every_field_has_its_bound() -> None:
    env = platoon_v0.parallel_env(scenario="paper-dag", u_max=30.0, divergence_bound=40.0)
    space = env.observation_space("follower_1")
    layout = env.layout
    weight = float(env.graph.adjacency.max())
    high_of = {
        "state": 40.0,
        "input": 30.0,
        "sync": 2 * 40.0 * weight * (layout.slots + 1),
        "weight": weight,
        "reference": 1.0,
        "flag": 1.0,
    }
    for where, f in layout.placements():
        assert (space.high[where] == np.float32(high_of[f.bound])).all(), f.name
        low = 0.0 if f.bound in ("weight", "flag") else -high_of[f.bound]
        assert (space.low[where] == np.float32(low)).all(), f.name
