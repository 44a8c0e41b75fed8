"""The batched TorchRL env (`baselines.rl.torchrl_batched`): TorchRL's own checks and transforms,
rollouts replayed bitwise on the bare batched env, seeds of platoons and of workers.

Every suite task: `check_env_specs` (unmodified), and a rollout of random actions, auto-resets
included, replayed on `PlatoonVectorEnv` (its default same-step auto-reset) seeded with the same
platoon seeds: observations, rewards, flags and masks equal bitwise.
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl", reason="torchrl is not installed (see .ci/constraints.txt)")

from torchrl.envs import (  # noqa: E402
    CatFrames,
    ParallelEnv,
    RewardSum,
    SerialEnv,
    StepCounter,
    TransformedEnv,
    VecNorm,
)
from torchrl.envs.utils import check_env_specs  # noqa: E402

from baselines.rl.torchrl_batched import (  # noqa: E402
    ACTION,
    MASK,
    OBS,
    REWARD,
    PlatoonTorchRLEnv,
    follower_episode_returns,
    live_agent_steps,
    worker_env_fns,
)
from baselines.rl.torchrl_env import GROUP  # noqa: E402
from platoon_env.suite import get_suite, training_seeds  # noqa: E402
from platoon_env.vector_env import PlatoonVectorEnv  # noqa: E402

pytestmark = pytest.mark.filterwarnings(
    "ignore::DeprecationWarning", "ignore:Support of VecNormV2:UserWarning"
)

SUITE = get_suite()
B = 3
SHORT = {"action_repeat": 10, "horizon": 1.0}  # 10 steps per episode
STEPS = 25


def task_kwargs(task: str) -> dict:
    return {**SUITE.env_kwargs(task), **SHORT}


def replay_on_bare_env(td, seeds: list[int], kwargs: dict) -> dict:
    """Step `PlatoonVectorEnv` (same-step auto-reset) with the actions of rollout `td`
    (batch `(B, T)`) and compare every step; returns the counts of ended episodes per kind."""
    b, steps = td.batch_size
    bare = PlatoonVectorEnv(b, **kwargs)
    obs, infos = bare.reset(seed=seeds)
    ends = {"terminated": 0, "truncated": 0, "partial_resets": 0}
    for t in range(steps):
        step = td[:, t]
        np.testing.assert_array_equal(step[OBS].numpy(), obs)
        live = infos.get("active", np.ones(obs.shape[:2], dtype=bool))
        np.testing.assert_array_equal(step[MASK].numpy(), live)
        obs, reward, terminated, truncated, infos = bare.step(step[ACTION].numpy())
        nxt = step["next"]
        np.testing.assert_array_equal(nxt[REWARD].numpy()[..., 0], reward.astype(np.float32))
        np.testing.assert_array_equal(nxt["terminated"].numpy()[:, 0], terminated)
        np.testing.assert_array_equal(nxt["truncated"].numpy()[:, 0], truncated)
        ended = terminated | truncated
        np.testing.assert_array_equal(nxt["done"].numpy()[:, 0], ended)
        final = np.where(ended[:, None, None], infos.get("final_obs", obs), obs)
        np.testing.assert_array_equal(nxt[OBS].numpy(), final)
        done = nxt[GROUP, "done"].numpy()[..., 0]
        # The last step's mask is that of the episode that ended, whose followers are done.
        last_live = (
            infos["final_info"]["active"] if "active" in infos.get("final_info", {}) else live
        )
        last_live = np.where(ended[:, None], last_live, live)
        np.testing.assert_array_equal(done, ended[:, None] | ~last_live)
        ends["terminated"] += int(terminated.sum())
        ends["truncated"] += int(truncated.sum())
        ends["partial_resets"] += int(ended.any() and not ended.all())
    return ends


@pytest.mark.parametrize("task", SUITE.task_names)
def test_check_env_specs(task: str) -> None:
    env = PlatoonTorchRLEnv(B, return_state=True, **task_kwargs(task))
    check_env_specs(env, seed=0)
    assert env.reset_keys == ["_reset"]
    n = env.n_agents
    assert env.full_action_spec[ACTION].shape == (B, n, 1)
    assert env.full_reward_spec[REWARD].shape == (B, n, 1)
    assert env.full_done_spec["done"].shape == (B, 1)
    assert env.observation_spec[GROUP, "done"].shape == (B, n, 1)
    assert env.observation_spec["state"].shape == (B, 2 * (n + 1))


@pytest.mark.parametrize("task", SUITE.task_names)
def test_rollout_replays_bitwise_on_the_bare_batched_env(task: str) -> None:
    torch.manual_seed(0)
    seeds = training_seeds(3, B)
    env = PlatoonTorchRLEnv(B, seed=seeds, **task_kwargs(task))
    td = env.rollout(STEPS, break_when_any_done=False)
    assert td.batch_size == (B, STEPS)
    ends = replay_on_bare_env(td, seeds, task_kwargs(task))
    assert ends["terminated"] + ends["truncated"] >= 2 * B  # every platoon auto-reset
    assert td[ACTION].abs().max() <= 1 and td[ACTION].std() > 0.3  # random actions


def test_platoons_end_and_restart_on_their_own() -> None:
    """Full throttle in platoon 0 only: it diverges and restarts while the others go on (a partial
    reset through `"_reset"`), step for step the bare env's."""
    kwargs = {"scenario": "paper", "action_repeat": 5, "horizon": 2.0, "divergence_bound": 20.0}
    env = PlatoonTorchRLEnv(B, seed=0, **kwargs)

    def throttle_first(td):
        action = torch.zeros(env.full_action_spec[ACTION].shape)
        action[0] = 1.0
        return td.set(ACTION, action)

    td = env.rollout(20, policy=throttle_first, break_when_any_done=False)
    ends = replay_on_bare_env(td, list(range(B)), kwargs)
    assert ends["terminated"] == ends["partial_resets"] == 4  # platoon 0 at steps 4, 9, 14, 19
    assert td["next", "terminated"][0, :, 0].nonzero().squeeze(-1).tolist() == [4, 9, 14, 19]
    assert not td["next", "done"][1:].any()  # the others (zero input) go on


def test_random_size_masks_the_padding() -> None:
    env = PlatoonTorchRLEnv(8, seed=training_seeds(0, 8), **task_kwargs("random-size"))
    td = env.rollout(20, break_when_any_done=False)
    live = td[MASK]
    assert len(set(live[:, 0].sum(-1).tolist())) >= 2  # platoons of different sizes
    padding = ~live
    assert not td[OBS][padding].any() and not td["next", REWARD][padding].any()
    assert td["next", GROUP, "terminated"][padding].all()
    assert not td["next", GROUP, "truncated"][padding].any()


def test_transforms_catframes_rewardsum_stepcounter_vecnorm() -> None:
    kwargs = task_kwargs("random")
    env = TransformedEnv(
        PlatoonTorchRLEnv(B, seed=0, **kwargs),
        CatFrames(N=3, dim=-1, in_keys=[OBS], out_keys=[(GROUP, "frames")]),
    )
    env.append_transform(RewardSum(in_keys=[REWARD], out_keys=[(GROUP, "episode_reward")]))
    env.append_transform(StepCounter())
    check_env_specs(env, seed=0)
    env.set_seed(0)
    td = env.rollout(STEPS, break_when_any_done=False)
    obs, frames = td[OBS], td[GROUP, "frames"]
    steps = td["next", "step_count"][..., 0]
    done = td["next", "done"][..., 0]
    rewards = td["next", REWARD]
    for b in range(B):
        start = 0
        for t in range(STEPS):
            k = t - start  # step of the episode
            assert steps[b, t] == k + 1
            expected = [obs[b, max(start, t - j)] for j in (2, 1, 0)]
            torch.testing.assert_close(frames[b, t], torch.cat(expected, -1), rtol=0, atol=0)
            if done[b, t]:
                episode = rewards[b, start : t + 1].sum(0)
                torch.testing.assert_close(
                    td["next", GROUP, "episode_reward"][b, t], episode, rtol=1e-5, atol=1e-2
                )
                start = t + 1
    assert done.sum() >= 2 * B

    norm = TransformedEnv(
        PlatoonTorchRLEnv(B, seed=0, **kwargs),
        VecNorm(in_keys=[OBS], new_api=True, reduce_batch_dims=True),
    )
    check_env_specs(norm, seed=0)
    td = norm.rollout(STEPS, break_when_any_done=False)
    stats = norm.transform.to_observation_norm()
    n, d = norm.observation_spec[OBS].shape[1:]
    assert stats.loc.shape == stats.scale.shape == (n, d)  # per follower, over the platoons
    raw = td.select(OBS).apply(lambda x: x * stats.scale + stats.loc)
    assert torch.isfinite(td[OBS]).all() and td[OBS].abs().max() < 20
    assert raw[OBS].abs().max() > td[OBS].abs().max()  # normalized: not the raw observations


def test_seeds_are_per_platoon_and_set_seed_chains_disjoint_blocks() -> None:
    kwargs = task_kwargs("random")
    env = PlatoonTorchRLEnv(B, seed=[10, 11, 12], **kwargs)
    first = env.reset()[OBS]
    bare = PlatoonVectorEnv(B, **kwargs)
    np.testing.assert_array_equal(first.numpy(), bare.reset(seed=10)[0])
    assert env.set_seed(100) == 100 + B
    np.testing.assert_array_equal(env.reset()[OBS].numpy(), bare.reset(seed=100)[0])
    # Without a new seed, resets continue each platoon's generator (new platoons).
    assert not torch.equal(env.reset()[OBS], first)
    serial = SerialEnv(2, lambda: PlatoonTorchRLEnv(B, **kwargs))
    serial.set_seed(7)
    obs = serial.reset()[OBS]
    np.testing.assert_array_equal(obs[0].numpy(), bare.reset(seed=7)[0])
    np.testing.assert_array_equal(obs[1].numpy(), bare.reset(seed=7 + B)[0])
    serial.close()


def test_bad_seeds_are_errors() -> None:
    with pytest.raises(ValueError, match="num_envs=3 platoon seeds"):
        PlatoonTorchRLEnv(B, seed=[1, 2])
    with pytest.raises(ValueError, match="seed must be an integer in"):
        PlatoonTorchRLEnv(B, seed=-1)
    with pytest.raises(TypeError, match="seed must be"):
        PlatoonTorchRLEnv(B, seed="0")
    with pytest.raises(ValueError, match="autoreset_mode"):
        PlatoonTorchRLEnv(B, autoreset_mode="same-step")


@pytest.mark.parametrize("batched", [SerialEnv, ParallelEnv])
def test_workers_of_the_factory_draw_their_own_platoons(batched) -> None:
    """`worker_env_fns`: each worker steps its own block of the run's training seeds, with no
    `set_seed`, in one process (`SerialEnv`) or several (`ParallelEnv`)."""
    kwargs = task_kwargs("random")
    env = batched(2, worker_env_fns(2, B, run_seed=5, **kwargs))
    try:
        obs = env.reset()[OBS]
    finally:
        env.close()
    seeds = training_seeds(5, 2 * B)
    bare = PlatoonVectorEnv(2 * B, **kwargs)
    np.testing.assert_array_equal(
        obs.reshape(2 * B, *obs.shape[2:]).numpy(), bare.reset(seed=seeds)[0]
    )
    assert not torch.equal(obs[0], obs[1])


def test_live_agent_steps_and_returns_per_live_follower() -> None:
    """`random-size`: agent-steps count the live followers; an episode's return is the mean over
    its live followers (not over the 8 possible ones)."""
    env = TransformedEnv(
        PlatoonTorchRLEnv(4, seed=training_seeds(1, 4), **task_kwargs("random-size")),
        RewardSum(in_keys=[REWARD], out_keys=[(GROUP, "episode_reward")]),
    )
    td = env.rollout(STEPS, break_when_any_done=False)
    assert live_agent_steps(td) == sum(int(m.sum()) for m in td[MASK].unbind(0))
    assert live_agent_steps(td) < td[MASK].numel()
    expected = []
    for b in range(4):
        start = 0
        for t in range(STEPS):
            if td["next", "done"][b, t]:
                live = td[MASK][b, t]
                episode = td["next", REWARD][b, start : t + 1, :, 0].sum(0)
                expected.append((b, t, float(episode[live].mean())))
                start = t + 1
    got = follower_episode_returns(td)
    order = sorted(expected, key=lambda e: (e[0], e[1]))  # batch[done]: platoon-major here
    torch.testing.assert_close(got, torch.tensor([e[2] for e in order]), rtol=1e-5, atol=1e-3)


def test_batched_benchmark_runs() -> None:
    """`scripts/bench_torchrl.py --batched` (a smoke run): every loop is timed, the fractions
    are of the bare env's rate."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "bench_torchrl.py"
    spec = importlib.util.spec_from_file_location("bench_torchrl", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    result = bench.measure_batched(num_envs=8, steps=5, repeats=1)
    rates = result["agent_steps_per_s_median"]
    assert set(rates) == {"bare", "torchrl_collector", "torchrl_collector_actor"}
    assert all(r > 0 for r in rates.values())
    for name, fraction in result["fraction_of_bare"].items():
        assert fraction == pytest.approx(rates[name] / rates["bare"])
