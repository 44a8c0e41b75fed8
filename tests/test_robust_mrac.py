"""The robust modifications of the MRAC (`baselines.robust`, `MRACConfig.sigma_mod / e_mod /
dead_zone / gain_bounds`) against their defining equations, and each variant equal to the MRAC
when its modification is off."""

from __future__ import annotations

import numpy as np
import pytest
from mrac_laws import adaptation_error, expected_step, stacked

from baselines import make_policy
from baselines.mrac import GainBounds, MRACConfig, MRACPolicy, ideal_gains
from baselines.robust import GAIN_BOUNDS, ideal_gain_envelope
from platoon_env import platoon_v0
from platoon_env.observations import ObservationLayout
from platoon_env.recording import record_batch
from platoon_env.scenarios import RandomizationConfig

TIGHT = GainBounds(k_m=(1.0, 2.0), k_r=1.0, uhat=20.0, k_e=(1.0, 2.0), theta=0.5, w=0.4)
"""A box the paper's MRAC leaves within a few periods (so that the projection acts)."""


def warmed_up(scenario: str, config: MRACConfig, steps: int = 30, **env_kw):
    """The env and the policy after `steps` periods of the policy (gains away from zero)."""
    env = platoon_v0.parallel_env(scenario=scenario, **env_kw)
    policy = MRACPolicy(config, seed=0)
    obs, _ = env.reset(seed=0)
    policy.reset(env, seed=0)
    for _ in range(steps):
        obs, *_ = env.step(dict(zip(env.agents, policy.act(stacked(env, obs)[None])[0])))
    return env, policy, obs


def one_step(env, policy, obs) -> tuple[dict, dict, dict, dict]:
    """Gains before and after one more act, the observation's named parts, and the actions."""
    before = {k: v[0] for k, v in policy.gains().items()}
    action = policy.act(stacked(env, obs)[None])[0]
    after = {k: v[0] for k, v in policy.gains().items()}
    parts = {k: v.astype(np.float64) for k, v in env.split_observation(stacked(env, obs)).items()}
    return before, after, parts, dict(zip(env.agents, action))


@pytest.mark.parametrize("scenario", ["paper", "paper-estimation", "paper-comm-loss", "paper-dag"])
@pytest.mark.parametrize(
    "changes",
    [
        {"sigma_mod": 0.5},
        {"e_mod": 0.05},
        {"dead_zone": "median"},
        {"gain_bounds": TIGHT},
        {"gain_bounds": TIGHT, "e_mod": 0.05, "sigma_mod": 0.5, "dead_zone": "median"},
    ],
    ids=["sigma", "emod", "deadzone", "projection", "all"],
)
def test_one_step_of_each_robust_law_is_its_defining_equation(scenario, changes):
    """After 30 periods of the plain MRAC, one step of the modified laws from the same gains and
    observation equals the equations of `tests/mrac_laws.py`; the dead zone is set at the median
    `|beta_i|` of that step, so that it holds some agents and frees others."""
    env, plain, obs = warmed_up(scenario, MRACConfig())
    parts = {k: v.astype(np.float64) for k, v in env.split_observation(stacked(env, obs)).items()}
    if changes.get("dead_zone") == "median":
        beta = np.abs(adaptation_error(env, parts, MRACConfig()))
        changes = {**changes, "dead_zone": float(np.median(beta))}
    config = MRACConfig(**changes)
    policy = MRACPolicy(config, seed=0)
    policy.reset(env, seed=0)
    policy.act(stacked(env, obs)[None])  # the first call only reads the graph and acts
    policy.set_gains(**plain.gains())
    before, after, _, _ = one_step(env, policy, obs)
    want, u = expected_step(env, parts, before, config)
    for name in want:
        np.testing.assert_allclose(after[name], want[name], rtol=1e-9, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(policy.input()[0], u, rtol=1e-9, atol=1e-9)
    if config.gain_bounds is not None:  # the box acted
        assert any((np.abs(after[n]) == b).any() for n, b in [("k_e", 2.0), ("theta", 0.5)])


def zero_error(env, obs: dict) -> np.ndarray:
    """The stacked observation with every local error set to 0 (so `beta_i = 0`)."""
    o = stacked(env, obs)[None].copy()
    o[..., ObservationLayout(env.layout.slots).index("sync_error")] = 0.0
    return o


def test_sigma_modification_shrinks_every_gain_by_exp_decay_with_zero_error():
    """With `e_i = 0` the laws are silent and the sigma-modification alone acts:
    `g_{k+1} = (1 - sigma dt) g_k` for every gain (matching gains, estimators, both NN
    layers), step after step; the e-modification, scaled by `|beta_i|`, leaves them alone."""
    sigma = 2.0
    env, policy, obs = warmed_up("paper-estimation", MRACConfig(sigma_mod=sigma))
    dt = env.config.control_period
    start = policy.gains()
    o = zero_error(env, obs)
    for k in range(1, 6):
        policy.act(o)
        for name, g in policy.gains().items():
            np.testing.assert_allclose(g, start[name] * (1 - sigma * dt) ** k, rtol=1e-13,
                                       atol=0, err_msg=name)  # fmt: skip
    # the gains were away from zero (agent 1, Proposition 1, has no k_e)
    assert np.abs(start["k_e"][:, 1:]).min() > 0 and np.abs(start["theta"]).min() > 0
    assert np.abs(start["uhat"][:, 1:, 0]).min() > 0
    env, policy, obs = warmed_up("paper-estimation", MRACConfig(e_mod=0.5))
    start = policy.gains()
    policy.act(zero_error(env, obs))
    for name, g in policy.gains().items():
        np.testing.assert_array_equal(g, start[name], err_msg=name)


def test_dead_zone_stops_adaptation_inside_it():
    """Along an episode with a dead zone, at every period each follower whose `|beta_i|`
    (from its observation) is within the zone keeps every gain exactly, and the others move
    (`paper-estimation`: every gain is adaptive, no estimator tracks a received input)."""
    delta = 50.0
    config = MRACConfig(dead_zone=delta)
    env = platoon_v0.parallel_env(scenario="paper-estimation")
    policy = MRACPolicy(config, seed=0)
    obs, _ = env.reset(seed=0)
    policy.reset(env, seed=0)
    obs, *_ = env.step(dict(zip(env.agents, policy.act(stacked(env, obs)[None])[0])))
    inside = outside = 0
    for _ in range(600):
        before, after, parts, action = one_step(env, policy, obs)
        beta = np.abs(adaptation_error(env, parts, config))
        for i in range(len(beta)):
            moved = any(not np.array_equal(after[n][i], before[n][i]) for n in after)
            assert moved == (beta[i] > delta), (i, beta[i])
            inside, outside = inside + (beta[i] <= delta), outside + (beta[i] > delta)
        obs, *_ = env.step(action)
    assert inside > 100 and outside > 100, (inside, outside)


def test_projection_keeps_every_gain_in_its_box():
    """At measurement noise 0.1, where the unmodified gains drift far out (docs/realism.md),
    every gain stays within the box after every period, the documented box and a tight one,
    and the tight box is reached (the projection acts)."""
    for bounds in (GAIN_BOUNDS, TIGHT):
        env = platoon_v0.vector_env(4, scenario="random", measurement_noise=0.1)
        policy = MRACPolicy(MRACConfig(gain_bounds=bounds), seed=0)
        obs, _ = env.reset(seed=[1000, 1001, 1002, 1003])
        env.reset_policy(policy)
        box = {"k_m": np.array(bounds.k_m), "k_r": bounds.k_r, "uhat": bounds.uhat,
               "k_e": np.array(bounds.k_e), "theta": bounds.theta, "W": bounds.w}  # fmt: skip
        reached = set()
        for _ in range(1500):
            obs, _, _, _, info = env.step(policy.act(obs))
            env.reset_policy(policy, info["reset_mask"])
            for name, g in policy.gains().items():
                assert (np.abs(g) <= box[name]).all(), name
                if (np.abs(g) == box[name]).any():
                    reached.add(name)
        if bounds is TIGHT:
            assert {"k_m", "k_e", "theta"} <= reached, reached


def test_the_documented_box_holds_every_ideal_gain_the_ranges_can_draw():
    """`ideal_gain_envelope` against the ideal gains of 300 drawn platoons (every one within
    it, and the largest close to it), and the default box holds it."""
    env = platoon_v0.vector_env(300, scenario="random")
    env.reset(seed=list(range(300)))
    plants, graphs = env.plant, env.graphs
    envelope = ideal_gain_envelope(RandomizationConfig(), u_max=50.0)
    peak = {"k_m": np.zeros(2), "k_e": np.zeros(2), "k_r": 0.0}
    for k, graph in enumerate(graphs):
        plant = type(plants)(*(getattr(plants, f)[k] for f in ("a1", "a2", "b1", "x0")),
                             plants.family, plants.coefficients[k])  # fmt: skip
        ideal = ideal_gains(plant, graph, env.layout.slots)
        peak["k_m"] = np.maximum(peak["k_m"], np.abs(ideal["k_m"]).reshape(-1, 2).max(0))
        peak["k_e"] = np.maximum(peak["k_e"], np.abs(ideal["k_e"]).max(0))
        peak["k_r"] = max(peak["k_r"], float(np.abs(ideal["k_r"]).max()))
    for name in ("k_m", "k_e"):
        assert (peak[name] <= np.array(envelope[name])).all(), name
        assert (peak[name] >= 0.7 * np.array(envelope[name])).all(), name  # corners are reached
        assert (np.array(envelope[name]) <= np.array(getattr(GAIN_BOUNDS, name))).all(), name
    assert 0.7 * envelope["k_r"] <= peak["k_r"] <= envelope["k_r"] <= GAIN_BOUNDS.k_r
    assert envelope["uhat"] <= GAIN_BOUNDS.uhat


HUGE = GainBounds(k_m=(1e9, 1e9), k_r=1e9, uhat=1e9, k_e=(1e9, 1e9), theta=1e9, w=1e9)
OFF = {
    "mrac-sigma": ("mrac-sigma", {"sigma_mod": 0.0}),
    "mrac-emod": ("mrac-emod", {"e_mod": 0.0}),
    "mrac-deadzone": ("mrac-deadzone", {"dead_zone": 0.0}),
    "mrac-projection": ("mrac-projection", {"gain_bounds": None}),
    "mrac-robust": ("mrac-robust", {"gain_bounds": None, "e_mod": 0.0}),
    "mrac-lag": ("mrac-lag", {}),  # no lag in these scenarios: the estimate stays 0
    "mrac-lag-robust": ("mrac-lag-robust", {"gain_bounds": None, "e_mod": 0.0}),
    "a box that never binds": ("mrac-projection", {"gain_bounds": HUGE}),
}
"""Each variant with its modification off: (registry name, overrides)."""


@pytest.mark.parametrize("label", list(OFF))
@pytest.mark.parametrize(
    "scenario, env_kw",
    [("paper", {}), ("paper-estimation", {}), ("paper-comm-loss", {}),
     ("random", {"measurement_noise": 0.05})],
)  # fmt: skip
def test_each_variant_with_its_modification_off_is_the_mrac_bitwise(label, scenario, env_kw):
    """Same episodes (4 platoons, 600 periods), same trajectories, inputs and final gains,
    bit for bit."""
    seeds = [1000, 1001, 1002, 1003]
    name, overrides = OFF[label]
    runs = []
    for policy in (make_policy("mrac"), make_policy(name, **overrides)):
        env = platoon_v0.vector_env(4, scenario=scenario, autoreset_mode="NextStep", **env_kw)
        runs.append((record_batch(env, policy, seeds, steps=600, policy_seed=seeds), policy))
    (a, pa), (b, pb) = runs
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.inputs, b.inputs)
    np.testing.assert_array_equal(a.commanded, b.commanded)
    for key, value in pa.gains().items():
        np.testing.assert_array_equal(value, pb.gains()[key], err_msg=key)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"sigma_mod": -0.1}, "sigma_mod"),
        ({"e_mod": float("nan")}, "e_mod"),
        ({"dead_zone": True}, "dead_zone"),
        ({"gain_bounds": {"theta": 0.1}}, "init_scale"),
        ({"gain_bounds": {"k_m": (1.0,)}}, "k_m"),
        ({"gain_bounds": {"uhat": 0.0}}, "uhat"),
        ({"gain_bounds": "tight"}, "gain_bounds"),
    ],
)
def test_bad_robust_settings_are_errors_naming_the_field(changes, message):
    with pytest.raises(ValueError, match=message):
        MRACConfig(**changes)


def test_a_sigma_too_large_for_the_period_is_an_error_at_reset():
    env = platoon_v0.parallel_env(scenario="paper")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"sigma_mod .* control_period must be < 1"):
        MRACPolicy(sigma_mod=100.0).reset(env)
