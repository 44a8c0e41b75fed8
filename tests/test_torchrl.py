"""TorchRL: the platoon through ``PettingZooWrapper`` (``baselines.rl.torchrl_env``).

Every scenario: TorchRL's spec check, and rollouts (random actions, and a policy) replayed on the
bare ParallelEnv with the same seed and actions: observations and rewards equal bitwise (float32),
episode ends (horizon: truncated, divergence: terminated) at the same steps, auto-resets onto the
same next episode. ``random-size``: episodes of fewer followers than the 8 possible ones are
padded and masked, and last their whole horizon.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl", reason="torchrl is not installed (see .ci/constraints.txt)")

from tensordict.nn import TensorDictModule  # noqa: E402
from torchrl.envs import PettingZooWrapper  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402
from torchrl.modules import MultiAgentMLP  # noqa: E402

from baselines.rl.torchrl_env import GROUP, PlatoonPettingZooWrapper, make_torchrl_env  # noqa: E402
from platoon_env import platoon_v0  # noqa: E402
from platoon_env.scenarios import SCENARIOS  # noqa: E402

pytestmark = pytest.mark.filterwarnings(
    "ignore:PettingZoo in TorchRL is tested:UserWarning",
    "ignore::DeprecationWarning",
)

# 0.1 s decision period, 1 s episodes: 10 steps per episode.
# Random actions over episodes that end at the horizon (a wide bound: no divergence).
SHORT = {"action_repeat": 10, "horizon": 1.0, "divergence_bound": 1e3}
STEPS = 25  # two whole episodes and part of a third


def replay(td, scenario: str, seed: int, env_kwargs: dict) -> dict:
    """Step the bare ParallelEnv with the actions of TorchRL rollout ``td`` (reset with ``seed``,
    then unseeded resets after each episode, as the wrapper does) and check every step against
    ``td``: observations, rewards, per-agent and episode done flags, masks, padding of absent
    agents. Returns what was seen: the size of each episode of ``td`` and the steps that end one."""
    env = platoon_v0.parallel_env(scenario=scenario, **env_kwargs)
    possible = env.possible_agents
    obs, _ = env.reset(seed=seed)
    sizes, ends = [len(env.agents)], []
    for t in range(td.shape[0]):
        agents = list(env.agents)
        n = len(agents)
        assert possible[:n] == agents
        step = td[t]
        # The observation the policy saw, the mask of the agents acting.
        seen = step[GROUP, "observation"].numpy()
        np.testing.assert_array_equal(seen[:n], np.stack([obs[a] for a in agents]))
        assert not seen[n:].any(), "absent agents are padded with zeros"
        assert step[GROUP, "mask"].tolist() == [k < n for k in range(len(possible))]
        action = step[GROUP, "action"].numpy()
        assert action.shape == (len(possible), 1) and action.dtype == np.float32
        obs, rewards, terminations, truncations, _ = env.step(
            {a: action[k] for k, a in enumerate(agents)}
        )
        nxt = step["next"]
        reward = nxt[GROUP, "reward"].numpy()[:, 0]
        np.testing.assert_array_equal(
            reward[:n], np.array([rewards[a] for a in agents], dtype=np.float32)
        )
        assert not reward[n:].any()
        np.testing.assert_array_equal(
            nxt[GROUP, "observation"].numpy()[:n], np.stack([obs[a] for a in agents])
        )
        terminated, truncated = terminations[agents[0]], truncations[agents[0]]
        assert nxt["terminated"].item() == terminated
        assert nxt["truncated"].item() == truncated
        assert nxt["done"].item() == (terminated or truncated)
        assert nxt[GROUP, "terminated"][:n].all().item() == terminated
        assert nxt[GROUP, "truncated"][:n].all().item() == truncated
        if terminated or truncated:
            ends.append((t, "terminated" if terminated else "truncated"))
            obs, _ = env.reset()
            if t + 1 < td.shape[0]:
                sizes.append(len(env.agents))
    return {"sizes": sizes, "ends": ends}


def seeded_rollout(env, seed: int, steps: int, policy=None):
    """``steps`` steps from ``env.reset(seed=seed)``, auto-resetting at episode ends."""
    td0 = env.reset(seed=seed)
    return env.rollout(
        steps, policy=policy, auto_reset=False, tensordict=td0, break_when_any_done=False
    )


@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_check_env_specs_and_shapes(scenario: str) -> None:
    env = make_torchrl_env(scenario, seed=0, return_state=True, **SHORT)
    check_env_specs(env, seed=0)
    bare = platoon_v0.parallel_env(scenario=scenario)
    m, obs_dim = len(bare.possible_agents), bare.observation_space("follower_1").shape[0]
    assert env.group_map == {GROUP: bare.possible_agents}
    action_spec = env.full_action_spec[GROUP, "action"]
    assert action_spec.shape == (m, 1) and action_spec.dtype == torch.float32
    assert action_spec.space.low.min().item() == -1.0 and action_spec.space.high.max().item() == 1
    assert env.observation_spec[GROUP, "observation"].shape == (m, obs_dim)
    assert env.observation_spec[GROUP, "mask"].shape == (m,)
    assert env.observation_spec["state"].shape == bare.state_space.shape
    assert env.full_reward_spec[GROUP, "reward"].shape == (m, 1)


@pytest.mark.parametrize("scenario", list(SCENARIOS))
def test_random_rollout_matches_bare_env(scenario: str) -> None:
    torch.manual_seed(0)
    env = make_torchrl_env(scenario, seed=0, **SHORT)
    td = seeded_rollout(env, seed=3, steps=STEPS)
    assert td.batch_size == (STEPS,)
    seen = replay(td, scenario, seed=3, env_kwargs=SHORT)
    # Horizon 10 steps: truncated at steps 9 and 19, auto-reset in between.
    assert seen["ends"] == [(9, "truncated"), (19, "truncated")]
    assert td["next", "done"].squeeze(-1).nonzero().squeeze(-1).tolist() == [9, 19]
    actions = td[GROUP, "action"]
    assert actions.abs().max() <= 1 and actions.std() > 0.3  # uniform in [-1, 1]


def test_divergence_terminates_like_the_bare_env() -> None:
    """Full throttle diverges: ``terminated`` (not ``truncated``) at the bare env's step."""
    kwargs = {"action_repeat": 5, "horizon": 2.0, "divergence_bound": 20.0}  # 40 steps
    env = make_torchrl_env("paper", seed=0, **kwargs)
    td0 = env.reset(seed=0)

    def full_throttle(td):
        return td.set((GROUP, "action"), torch.ones(env.full_action_spec[GROUP, "action"].shape))

    td = env.rollout(
        12, policy=full_throttle, auto_reset=False, tensordict=td0, break_when_any_done=False
    )
    seen = replay(td, "paper", seed=0, env_kwargs=kwargs)
    assert seen["ends"] == [(4, "terminated"), (9, "terminated")]
    assert not td["next", "truncated"].any()


def _mlp_policy(env, seed: int) -> TensorDictModule:
    """A deterministic parameter-shared MLP policy, actions squashed into [-1, 1]."""
    torch.manual_seed(seed)
    m, obs_dim = env.observation_spec[GROUP, "observation"].shape
    mlp = MultiAgentMLP(
        n_agent_inputs=obs_dim,
        n_agent_outputs=1,
        n_agents=m,
        centralized=False,
        share_params=True,
        depth=2,
        num_cells=32,
    )
    return TensorDictModule(
        torch.nn.Sequential(mlp, torch.nn.Tanh()),
        in_keys=[(GROUP, "observation")],
        out_keys=[(GROUP, "action")],
    )


@pytest.mark.parametrize("scenario", ["paper", "random-size"])
def test_policy_rollout_matches_bare_env(scenario: str) -> None:
    env = make_torchrl_env(scenario, seed=0, **SHORT)
    policy = _mlp_policy(env, seed=1)
    with torch.no_grad():
        td = seeded_rollout(env, seed=5, steps=STEPS, policy=policy)
        # The actions are the policy's for the observations of that step (recomputed as one
        # batch: rounding-level differences from the step-by-step matmuls).
        recomputed = policy(td.select((GROUP, "observation")).clone())[GROUP, "action"]
    torch.testing.assert_close(td[GROUP, "action"], recomputed, rtol=1e-6, atol=1e-6)
    assert td[GROUP, "action"].abs().max() < 1
    replay(td, scenario, seed=5, env_kwargs=SHORT)


def test_random_size_pads_and_masks_smaller_platoons() -> None:
    """Episodes of 4 to 8 followers in one rollout: each lasts its whole horizon (the episode done
    flag is the *all* of the live agents', not the *any* of the padded ones), absent followers are
    masked out with zero observations and rewards."""
    torch.manual_seed(0)
    env = make_torchrl_env("random-size", seed=0, **SHORT)
    td = seeded_rollout(env, seed=1, steps=60)
    seen = replay(td, "random-size", seed=1, env_kwargs=SHORT)
    assert seen["ends"] == [(t, "truncated") for t in range(9, 60, 10)]
    sizes = seen["sizes"]
    assert len(set(sizes)) >= 3 and min(sizes) < 8, sizes
    live = td[GROUP, "mask"].sum(-1)
    assert live.tolist() == [n for n in sizes for _ in range(10)]
    # Absent agents: done (so a masked loss ignores them), zero reward; the episode is not done.
    absent = ~td[GROUP, "mask"]
    assert td["next", GROUP, "done"].squeeze(-1)[absent].all()
    assert not td["next", GROUP, "reward"].squeeze(-1)[absent].any()
    assert not td["next", "done"].squeeze(-1)[[t for t in range(60) if t % 10 != 9]].any()


def test_random_size_needs_the_padding_wrapper() -> None:
    """Canary: TorchRL's own wrapper still fails at reset on an episode of fewer agents than the
    possible ones; if this starts to pass, :class:`PlatoonPettingZooWrapper` can go."""
    bare = platoon_v0.parallel_env(scenario="random-size", **SHORT)
    seed = next(s for s in range(100) if len(bare.reset(seed=s)[0]) < 8)
    with pytest.raises(KeyError, match="follower_"):
        PettingZooWrapper(
            env=platoon_v0.parallel_env(scenario="random-size", **SHORT),
            use_mask=True,
            done_on_any=False,
            seed=seed,
        )
    env = PlatoonPettingZooWrapper(
        env=platoon_v0.parallel_env(scenario="random-size", **SHORT),
        use_mask=True,
        done_on_any=False,
        seed=seed,
    )
    assert env.reset(seed=seed)[GROUP, "mask"].sum().item() == len(bare.reset(seed=seed)[0])


def test_overhead_benchmark_runs_on_the_same_actions() -> None:
    """``scripts/bench_torchrl.py`` (a smoke run): its reward check passes, the numbers add up."""
    path = Path(__file__).resolve().parents[1] / "scripts" / "bench_torchrl.py"
    spec = importlib.util.spec_from_file_location("bench_torchrl", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    result = bench.measure_overhead(steps=30, repeats=1, check_steps=50)
    median = result["us_per_step_median"]
    assert set(median) == {"bare", "torchrl_step", "torchrl_rollout"}
    assert all(v > 0 for v in median.values())
    for name, overhead in result["overhead_us_per_step"].items():
        assert overhead == pytest.approx(median[name] - median["bare"])
