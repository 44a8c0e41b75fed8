"""BenchMARL: the platoon tasks (``baselines.rl.benchmarl_task``) and tiny experiments end to end.

The task's env is the batched TorchRL env (one env of ``num_envs`` platoons). The experiments run
on the CPU for a few hundred frames, with the CSV logger only, into ``tmp_path`` (also the
working directory), no checkpoints, no videos. What they collected is replayed on the bare
ParallelEnv: the rewards BenchMARL trains on are the env's for the actions it sent, and the
logged returns are those of the collected episodes. The training and evaluation envs draw
their own platoons of the run's training seeds. Torch runs on one thread in these tests.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("benchmarl", reason="benchmarl is not installed (see .ci/constraints.txt)")
torch = pytest.importorskip("torch")

from benchmarl.algorithms import IddpgConfig, IppoConfig, MappoConfig, MasacConfig  # noqa: E402
from benchmarl.experiment import Callback, Experiment, ExperimentConfig  # noqa: E402
from benchmarl.models import MlpConfig  # noqa: E402

from baselines.rl.benchmarl_task import (  # noqa: E402
    DEFAULT_CONFIG,
    ENV_NAME,
    PlatoonClass,
    PlatoonTask,
    scenario_of,
    task_name,
)
from baselines.rl.torchrl_env import GROUP  # noqa: E402
from platoon_env import platoon_v0  # noqa: E402
from platoon_env.scenarios import SCENARIOS  # noqa: E402
from platoon_env.suite import training_seeds  # noqa: E402
from platoon_env.vector_env import PlatoonVectorEnv  # noqa: E402

pytestmark = pytest.mark.filterwarnings(
    "ignore:PettingZoo in TorchRL is tested:UserWarning",
    "ignore::DeprecationWarning",
    "ignore:No episode terminated this iteration:UserWarning",
)


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Training on one thread: with the CPU shared (``pytest -n 2``), torch's default of one
    thread per core made a 200-frame PPO update ~10x slower here."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# 0.1 s decisions, 2 s episodes: 20 steps; 2 envs x 100 steps per batch = 5 episodes each.
TASK_CONFIG = {"action_repeat": 10, "horizon": 2.0, "divergence_bound": 1e3}  # no divergence
EPISODE = 20


def tiny_config(save_folder: Path, frames: int = 400, frames_per_batch: int = 200):
    """BenchMARL's default experiment config, cut down to a CPU smoke run into ``save_folder``."""
    save_folder.mkdir()  # BenchMARL makes only the run's folder in it
    config = ExperimentConfig.get_from_yaml()
    config.sampling_device = config.train_device = config.buffer_device = "cpu"
    config.max_n_frames = frames
    config.on_policy_collected_frames_per_batch = frames_per_batch
    config.on_policy_n_envs_per_worker = 2
    config.on_policy_n_minibatch_iters = 2
    config.on_policy_minibatch_size = 100
    config.evaluation = False
    config.render = False
    config.loggers = ["csv"]
    config.create_json = False
    config.save_folder = str(save_folder)
    config.checkpoint_interval = 0
    config.checkpoint_at_end = False
    return config


class Recorder(Callback):
    """Keeps a copy of every collected batch and the policy's parameters before training."""

    def __init__(self) -> None:
        super().__init__()
        self.batches: list = []
        self.evaluations: list = []
        self.initial_params: list[torch.Tensor] = []

    def on_evaluation_end(self, rollouts) -> None:
        self.evaluations.append([r.detach().clone() for r in rollouts])

    def on_setup(self) -> None:
        self.initial_params = [p.detach().clone() for p in self.experiment.policy.parameters()]

    def on_batch_collected(self, batch) -> None:
        self.batches.append(batch.detach().clone())


def small_models():
    model = MlpConfig.get_from_yaml()
    model.num_cells = [32, 32]
    return model


def read_scalar(folder: Path, name: str) -> list[float]:
    (path,) = folder.rglob(f"scalars/{name}.csv")
    with path.open() as f:
        return [float(row[1]) for row in csv.reader(f)]


def test_one_member_per_named_scenario() -> None:
    assert [task.name for task in PlatoonTask] == [task_name(s) for s in SCENARIOS]
    assert [task.name for task in PlatoonTask][:4] == [
        "PAPER",
        "PAPER_ESTIMATION",
        "PAPER_COMM_LOSS",
        "PAPER_DAG",
    ]
    assert PlatoonTask.env_name() == ENV_NAME
    for member in PlatoonTask:
        task = member.get_task()
        assert isinstance(task, PlatoonClass)
        assert task.scenario == scenario_of(member.name) and task.scenario in SCENARIOS
        assert task.config == DEFAULT_CONFIG
        assert task.env_kwargs()["scenario"] == task.scenario
        bare = platoon_v0.parallel_env(scenario=task.scenario, action_repeat=10)
        assert task.max_steps(None) == bare.max_cycles == 400
        env = task.get_env_fun(num_envs=3, continuous_actions=True, seed=0, device="cpu")()
        assert env.batch_size == (3,)
        assert task.group_map(env) == {GROUP: bare.possible_agents}
        assert set(task.observation_spec(env)[GROUP].keys()) == {"observation"}
        assert task.observation_spec(env)[GROUP, "observation"].shape == (
            len(bare.possible_agents),
            bare.observation_space("follower_1").shape[0],
        )
        assert task.state_spec(env)["state"].shape == bare.state_space.shape
        assert task.action_mask_spec(env) is None and task.info_spec(env) is None
        assert task.action_spec(env)[GROUP, "action"].shape == (len(bare.possible_agents), 1)


def test_config_is_checked_and_read_from_yaml(tmp_path: Path) -> None:
    task = PlatoonTask.RANDOM_SIZE.get_task(config={"horizon": 1.0, "n_followers": 5})
    assert task.config == {**DEFAULT_CONFIG, "horizon": 1.0, "n_followers": 5}
    assert task.max_steps(None) == 10
    env = task.get_env_fun(num_envs=2, continuous_actions=True, seed=0, device="cpu")()
    assert env.reset()[GROUP, "mask"].sum(-1).tolist() == [5, 5]
    with pytest.raises(ValueError, match="horizn"):
        PlatoonTask.PAPER.get_task(config={"horizn": 1.0})
    with pytest.raises(ValueError, match="scenario"):
        PlatoonTask.PAPER.get_task(config={"scenario": "random"})
    path = tmp_path / "paper.yaml"
    path.write_text("action_repeat: 5\nhorizon: 1.0\n")
    task = PlatoonTask.PAPER.get_from_yaml(str(path))
    assert task.config == {**DEFAULT_CONFIG, "action_repeat": 5, "horizon": 1.0}
    assert task.max_steps(None) == 20


def test_env_functions_draw_disjoint_slices_of_the_run_seeds() -> None:
    """Each env function a task builds steps the next platoons of the run's training seeds
    (BenchMARL: the evaluation env first, then the training env); calling one function again
    builds the same platoons."""
    task = PlatoonTask.RANDOM.get_task(config=TASK_CONFIG)
    make_eval = task.get_env_fun(num_envs=3, continuous_actions=True, seed=4, device="cpu")
    make_train = task.get_env_fun(num_envs=2, continuous_actions=True, seed=4, device="cpu")
    evaluation, training = make_eval().reset(), make_train().reset()
    torch.testing.assert_close(make_train().reset(), training, rtol=0, atol=0)
    bare = PlatoonVectorEnv(5, **task.env_kwargs())
    obs, _ = bare.reset(seed=training_seeds(4, 5))
    np.testing.assert_array_equal(evaluation[GROUP, "observation"].numpy(), obs[:3])
    np.testing.assert_array_equal(training[GROUP, "observation"].numpy(), obs[3:])
    firsts = [tuple(x.flatten().tolist()) for x in obs]
    assert len(set(firsts)) == 5  # five different platoons
    with pytest.raises(ValueError, match="run seed"):
        task.get_env_fun(num_envs=2, continuous_actions=True, seed=2**11, device="cpu")


def replay_paper(batch) -> list[float]:
    """Replay each collection env of ``batch`` (shape (envs, steps), from fresh resets) on the
    bare ``paper`` env with the same actions; check rewards and episode ends; return the
    mean-over-followers return of every episode, in the order BenchMARL's logger sees them."""
    env = platoon_v0.parallel_env(scenario="paper", **TASK_CONFIG)
    returns: dict[tuple[int, int], float] = {}
    for e in range(batch.shape[0]):
        env.reset(seed=0)  # paper: the same platoon whatever the seed
        total = np.zeros(len(env.agents), dtype=np.float32)
        for t in range(batch.shape[1]):
            action = batch[e, t][GROUP, "action"].numpy()
            agents = list(env.agents)
            _, rewards, _, truncations, _ = env.step({a: action[k] for k, a in enumerate(agents)})
            reward = np.array([rewards[a] for a in agents], dtype=np.float32)
            np.testing.assert_array_equal(
                batch[e, t]["next", GROUP, "reward"].numpy()[:, 0], reward
            )
            total += reward
            done = truncations[agents[0]]
            assert batch[e, t]["next", "done"].item() == done == ((t + 1) % EPISODE == 0)
            if done:
                logged = batch[e, t]["next", GROUP, "episode_reward"].numpy()[:, 0]
                np.testing.assert_allclose(logged, total, rtol=1e-5)
                returns[(t, e)] = float(logged.mean())
                env.reset()
                total[:] = 0
    return [returns[key] for key in sorted(returns)]  # time-major, as batch[done]


def test_ippo_on_paper_end_to_end(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # anything written to the working directory lands in tmp_path
    recorder = Recorder()
    experiment = Experiment(
        task=PlatoonTask.PAPER.get_task(config=TASK_CONFIG),
        algorithm_config=IppoConfig.get_from_yaml(),
        model_config=small_models(),
        critic_model_config=small_models(),
        seed=0,
        config=tiny_config(tmp_path / "runs"),
        callbacks=[recorder],
    )
    experiment.run()

    assert experiment.total_frames == 400 and experiment.n_iters_performed == 2
    assert len(recorder.batches) == 2
    first = recorder.batches[0]
    assert first.batch_size == (2, 100)
    assert first[GROUP, "action"].shape == (2, 100, 6, 1)
    assert first[GROUP, "action"].abs().max() <= 1
    # The rewards trained on are the env's for the actions sent; the logged return is theirs.
    returns = replay_paper(first)
    assert len(returns) == 10
    logged = read_scalar(tmp_path / "runs", "collection_reward_episode_reward_mean")
    assert len(logged) == 2
    assert logged[0] == pytest.approx(np.mean(returns), rel=1e-5)
    assert logged[1] == pytest.approx(experiment.mean_return, rel=1e-6)
    per_follower = read_scalar(tmp_path / "runs", "collection_platoon_follower_episode_reward_mean")
    assert per_follower[0] == pytest.approx(logged[0], rel=1e-5)  # fixed size: the same number
    # Training moved the policy.
    after = list(experiment.policy.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(recorder.initial_params, after))
    # Nothing but the run folder was written.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs"]
    assert not list(tmp_path.rglob("*.pt")) and not list(tmp_path.rglob("*.mp4"))


def test_mappo_on_random_size_uses_state_and_logs_per_follower_returns(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    recorder = Recorder()
    experiment = Experiment(
        task=PlatoonTask.RANDOM_SIZE.get_task(config=TASK_CONFIG),
        algorithm_config=MappoConfig.get_from_yaml(),
        model_config=small_models(),
        critic_model_config=small_models(),
        seed=0,
        config=tiny_config(tmp_path / "runs", frames=200),
        callbacks=[recorder],
    )
    experiment.run()
    assert experiment.total_frames == 200
    (batch,) = recorder.batches
    assert batch["state"].shape == (2, 100, 18)  # the centralized critic's input
    live = batch[GROUP, "mask"].sum(-1)
    assert live.min() >= 4 and live.max() <= 8 and live.min() < 8
    # Per-follower return of each ended episode, from the rewards of its followers.
    done = batch["next", "done"].squeeze(-1)
    rewards = batch["next", GROUP, "reward"].squeeze(-1)
    expected = []
    for t in range(EPISODE - 1, 100, EPISODE):  # time-major, as batch[done]
        for e in range(2):
            assert done[e, t]
            n = int(live[e, t])
            expected.append(rewards[e, t - EPISODE + 1 : t + 1, :n].sum(0).mean().item())
    assert int(done.sum()) == len(expected) == 10
    (logged,) = read_scalar(tmp_path / "runs", "collection_platoon_follower_episode_reward_mean")
    assert logged == pytest.approx(np.mean(expected), rel=1e-4)
    # BenchMARL's own mean counts the absent followers' zeros: sum over N followers / 8.
    (own,) = read_scalar(tmp_path / "runs", "collection_reward_episode_reward_mean")
    sizes = [int(live[e, t]) for t in range(EPISODE - 1, 100, EPISODE) for e in range(2)]
    assert own == pytest.approx(np.mean([r * n / 8 for r, n in zip(expected, sizes)]), rel=1e-4)


def test_training_and_evaluation_envs_draw_their_own_platoons(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """MAPPO on ``RANDOM`` with BenchMARL's evaluation: the 2 training platoons and the 3
    evaluation platoons are five different ones, the run's training seeds 3..4 and 0..2.
    ``parallel_collection`` is accepted and changes nothing: BenchMARL wraps only unbatched envs
    in a ``SerialEnv``/``ParallelEnv``; the batched env's platoons are its workers."""
    monkeypatch.chdir(tmp_path)
    recorder = Recorder()
    config = tiny_config(tmp_path / "runs", frames=200)
    config.parallel_collection = True
    config.evaluation = True
    config.evaluation_interval = 200
    config.evaluation_episodes = 3
    task = PlatoonTask.RANDOM.get_task(config=TASK_CONFIG)
    experiment = Experiment(
        task=task,
        algorithm_config=MappoConfig.get_from_yaml(),
        model_config=small_models(),
        critic_model_config=small_models(),
        seed=1,
        config=config,
        callbacks=[recorder],
    )
    experiment.run()
    (batch,) = recorder.batches
    (evaluation,) = recorder.evaluations
    assert len(evaluation) == 3 and evaluation[0].shape == (EPISODE,)
    bare = PlatoonVectorEnv(5, **task.env_kwargs())
    obs, _ = bare.reset(seed=training_seeds(1, 5))
    first_eval = np.stack([rollout[0][GROUP, "observation"].numpy() for rollout in evaluation])
    np.testing.assert_array_equal(first_eval, obs[:3])
    np.testing.assert_array_equal(batch[:, 0][GROUP, "observation"].numpy(), obs[3:])
    assert len({tuple(x.flatten().tolist()) for x in obs}) == 5


@pytest.mark.parametrize("algorithm", [IppoConfig, MasacConfig, IddpgConfig])
def test_one_iteration_of_other_algorithms(
    algorithm, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """IPPO and two off-policy algorithms (MASAC, IDDPG) run an iteration on the batched task."""
    monkeypatch.chdir(tmp_path)
    recorder = Recorder()
    config = tiny_config(tmp_path / "runs", frames=200)
    config.off_policy_collected_frames_per_batch = 200
    config.off_policy_n_envs_per_worker = 4
    config.off_policy_n_optimizer_steps = 2
    config.off_policy_train_batch_size = 64
    config.off_policy_memory_size = 1000
    experiment = Experiment(
        task=PlatoonTask.RANDOM_SIZE.get_task(config=TASK_CONFIG),
        algorithm_config=algorithm.get_from_yaml(),
        model_config=small_models(),
        critic_model_config=small_models(),
        seed=0,
        config=config,
        callbacks=[recorder],
    )
    experiment.run()
    assert experiment.n_iters_performed == 1 and experiment.total_frames == 200
    (batch,) = recorder.batches
    envs = 2 if algorithm is IppoConfig else 4
    assert batch.batch_size == (envs, 200 // envs)
    after = list(experiment.policy.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(recorder.initial_params, after))
