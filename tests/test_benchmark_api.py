"""The benchmark as a library (`baselines.benchmark`) and its command line with a user's
policies: every kind of policy through its adapter, policy files and modules outside the
repository, an installed package's entry point, the check step before any episode, results
that survive a crash or Ctrl-C and a resume that completes them with the same numbers."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from baselines import PlatoonPolicy
from baselines.benchmark import (
    CallablePolicy,
    PolicyError,
    as_policy,
    report_runs,
    resolve_policies,
    run_benchmark,
)
from baselines.benchmark.policies import ENTRY_POINT_GROUP, entry_points, parse_policy_args
from baselines.benchmark.runner import check_policies
from platoon_env.observations import ObservationLayout
from platoon_env.suite import get_suite
from platoon_env.vector_env import PlatoonVectorEnv

ROOT = Path(__file__).resolve().parents[1]
SUITE = get_suite("PlatoonSuite-v0")  # the API is suite-agnostic; v0 has the `paper` task
V0 = ("--suite", SUITE.name)
STEPS = round(SUITE.horizon / 0.01)  # control periods of one evaluation episode

POLICY_FILE = '''
import os
import time

import numpy as np

from platoon_env.observations import ObservationLayout

CALLS = {"batched": 0}
SYNC_ERROR = ObservationLayout(0).index("sync_error")


def pd(obs, kp=100.0, kd=30.0):
    e = obs[..., SYNC_ERROR]
    return np.clip(-(kp * e[..., :1] + kd * e[..., 1:]) / 50.0, -1.0, 1.0)


def make_policy():
    """A PD controller; crashes after CRASH_AFTER calls on a batch of more than one platoon
    (the evaluation's: the check step has one), sleeps SLEEP seconds per call."""
    crash = int(os.environ.get("CRASH_AFTER", "0"))
    sleep = float(os.environ.get("SLEEP", "0"))

    def act(obs):
        if obs.shape[0] > 1:
            CALLS["batched"] += 1
            if crash and CALLS["batched"] > crash:
                raise RuntimeError("the policy crashed")
        if sleep:
            time.sleep(sleep)
        return pd(obs)

    return act


def wrong_shape():
    return lambda obs: np.zeros(obs.shape[:-1])


def only_six(obs):
    if obs.shape[1] != 6:
        raise ValueError(f"trained on 6 followers, got {obs.shape[1]}")
    return pd(obs)
'''


SYNC_ERROR = ObservationLayout(0).index("sync_error")


def pd(obs: np.ndarray) -> np.ndarray:
    e = obs[..., SYNC_ERROR]
    return np.clip(-(100.0 * e[..., :1] + 30.0 * e[..., 1:]) / 50.0, -1.0, 1.0)


class PD(PlatoonPolicy):
    """The same PD as a PlatoonPolicy."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        return pd(obs)


@pytest.fixture
def policy_file(tmp_path_factory) -> Path:
    """A policy file outside the repository."""
    path = tmp_path_factory.mktemp("elsewhere") / "my_policies.py"
    path.write_text(POLICY_FILE)
    assert not path.resolve().is_relative_to(ROOT)
    return path


def benchmark_cli(*argv: str, env: dict | None = None, timeout: float = 300):
    return subprocess.run(
        [sys.executable, "scripts/benchmark.py", "--no-progress", "--no-plots", *argv],
        cwd=ROOT, capture_output=True, text=True, timeout=timeout,
        env={**os.environ, **(env or {})},
    )  # fmt: skip


def read_runs(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


# -- adapters ------------------------------------------------------------------------------------


def test_every_kind_of_policy_gives_the_same_episodes_through_its_adapter():
    """The same PD as an instance, a factory, a class, a plain function and a factory of a
    function: the same metrics; a registry name and a group of names in the same call."""
    result = run_benchmark(
        {"instance": PD(), "class": PD, "function": pd, "factory": lambda: pd,
         "zero": "zero", "group": ["zero", "nominal"]},
        suite=SUITE, tasks=["paper"], seeds=2, reps=50, plots=False,
    )  # fmt: skip
    metrics = result.results.metrics
    assert list(result.results.groups) == [
        "mrac", "instance", "class", "function", "factory", "zero", "group"
    ]  # fmt: skip
    assert result.results.groups["group"] == ["zero", "nominal"]
    reference = metrics["instance"][0]["paper"]
    assert reference["diverged"].tolist() == [0.0, 0.0]
    for label in ("class", "function", "factory"):
        for key, value in metrics[label][0]["paper"].items():
            np.testing.assert_array_equal(value, reference[key], err_msg=f"{label} {key}")
    np.testing.assert_array_equal(
        metrics["group"][0]["paper"]["tracking_iae"], metrics["zero"][0]["paper"]["tracking_iae"]
    )
    assert "| group | 2 |" in result.table and "| instance | 1 |" in result.table
    assert {row["algorithm"] for row in result.rows} == set(result.results.groups)


def test_callable_policy_checks_shapes_and_holds_its_decisions():
    calls = []

    def function(obs):
        calls.append(obs.shape)
        return np.full((*obs.shape[:-1], 1), float(len(calls)))

    policy = CallablePolicy(function, decision_period=3)
    env = PlatoonVectorEnv(2, scenario="paper")
    obs, _ = env.reset(seed=[1, 2])
    env.reset_policy(policy)
    actions = [policy.act(obs)[0, 0, 0] for _ in range(7)]
    assert actions == [1, 1, 1, 2, 2, 2, 3] and len(calls) == 3
    with pytest.raises(ValueError, match=r"returned actions of shape \(2, 6\)"):
        CallablePolicy(lambda obs: np.zeros(obs.shape[:-1])).act(obs)
    with pytest.raises(ValueError, match="decision_period must be >= 1"):
        CallablePolicy(pd, decision_period=0)


def test_as_policy_tells_factories_from_functions_and_rejects_the_rest():
    assert isinstance(as_policy(pd), CallablePolicy)  # one argument: obs -> actions
    assert isinstance(as_policy(lambda: pd), CallablePolicy)  # no argument: a factory
    assert isinstance(as_policy(PD), PD)
    instance = PD()
    assert as_policy(instance) is instance
    with pytest.raises(TypeError, match="give a PlatoonPolicy"):
        as_policy(42)
    with pytest.raises(TypeError, match="give a PlatoonPolicy"):
        as_policy(lambda a, b: None)


def test_an_sb3_model_runs_through_its_adapter():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    from baselines.benchmark import SB3ModelPolicy
    from baselines.rl.sb3_adapter import PlatoonVecEnv

    def vec_env(**kwargs):
        return PlatoonVecEnv(PlatoonVectorEnv(1, autoreset_mode="SameStep", **kwargs))

    model = PPO("MlpPolicy", vec_env(**SUITE.env_kwargs("paper")), n_steps=8, batch_size=48,
                seed=0, device="cpu")  # fmt: skip
    policy = as_policy(model)
    assert isinstance(policy, SB3ModelPolicy)
    batched = PlatoonVectorEnv(2, **SUITE.env_kwargs("paper"))
    obs, _ = batched.reset(seed=[1, 2])
    batched.reset_policy(policy)
    expected, _ = model.predict(obs.reshape(-1, obs.shape[-1]), deterministic=True)
    np.testing.assert_array_equal(policy.act(obs), expected.reshape(2, -1, 1))
    # the benchmark's check step on every task (a whole benchmark of it is the same loop as
    # any other policy's, 4000 predict calls per task: too slow for a unit test)
    check_policies(resolve_policies({"sb3": model}), SUITE, SUITE.task_names, SUITE.eval_seeds[0])
    small = PPO("MlpPolicy", vec_env(scenario="paper"), n_steps=8, batch_size=48, device="cpu")
    with pytest.raises(PolicyError, match="observes 14 values per follower"):
        check_policies(resolve_policies({"small": small}), SUITE, ["paper"], SUITE.eval_seeds[0])


def test_a_torchrl_module_runs_through_its_adapter():
    torch = pytest.importorskip("torch")
    pytest.importorskip("torchrl")
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torchrl.modules import ProbabilisticActor, TanhNormal

    from baselines.benchmark import TorchRLPolicy

    torch.manual_seed(0)
    obs_key, action_key = ("follower", "observation"), ("follower", "action")
    net = torch.nn.Sequential(torch.nn.Linear(19, 2), NormalParamExtractor())
    actor = ProbabilisticActor(
        TensorDictModule(net, in_keys=[obs_key], out_keys=[("follower", "loc"),
                                                           ("follower", "scale")]),
        in_keys={"loc": ("follower", "loc"), "scale": ("follower", "scale")},
        out_keys=[action_key], distribution_class=TanhNormal,
    )  # fmt: skip
    policy = as_policy(actor)
    assert isinstance(policy, TorchRLPolicy)
    env = PlatoonVectorEnv(2, **SUITE.env_kwargs("random-size"))
    obs, _ = env.reset(seed=[1, 2])
    env.reset_policy(policy)
    actions = policy.act(obs)
    assert actions.shape == (*obs.shape[:2], 1)
    np.testing.assert_array_equal(actions, policy.act(obs))  # deterministic: the same twice
    with torch.no_grad():
        loc, _ = net(torch.as_tensor(obs))
    # TorchRL's deterministic action of a TanhNormal: tanh of the location (its mode)
    np.testing.assert_allclose(actions, torch.tanh(loc).numpy(), rtol=1e-5, atol=1e-6)
    linear = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(19, 1), torch.nn.Tanh()),
                              in_keys=[obs_key], out_keys=[action_key])  # fmt: skip
    result = run_benchmark(
        {"torchrl": linear}, suite=SUITE, tasks=["paper"], seeds=1, reps=20, plots=False
    )
    assert np.isfinite(result.results.metrics["torchrl"][0]["paper"]["tracking_iae"]).all()


# -- policy specs --------------------------------------------------------------------------------


def test_a_policy_file_outside_the_repository_through_the_api(policy_file):
    result = run_benchmark(
        {"pd": f"{policy_file}:make_policy", "mine": PD()},
        suite=SUITE, tasks=["paper"], seeds=2, reps=50, plots=False,
    )  # fmt: skip
    assert result.results.groups["pd"] == [f"{policy_file}:make_policy"]
    ours, theirs = result.results.metrics["pd"][0]["paper"], result.results.metrics["mine"][0]
    for key, value in ours.items():
        np.testing.assert_array_equal(value, theirs["paper"][key], err_msg=key)


def test_a_module_attribute_and_the_spec_errors(policy_file, monkeypatch):
    monkeypatch.syspath_prepend(str(policy_file.parent))
    (run,) = [r for r in resolve_policies({"pd": "my_policies:make_policy"}) if r.label == "pd"]
    assert isinstance(run.make(), CallablePolicy)
    for spec, message in (
        ("no-such-policy", "unknown policy 'no-such-policy'"),
        (f"{policy_file.parent}/nope.py:make", "does not exist"),
        (f"{policy_file}:missing", "has no 'missing'; it defines"),
        ("no_such_module:make", "no module 'no_such_module'"),
    ):
        with pytest.raises(PolicyError, match=message):
            resolve_policies({"x": spec})
    with pytest.raises(PolicyError, match="reference policy"):
        resolve_policies({"mrac": PD()})
    with pytest.raises(PolicyError, match="appears twice"):
        parse_policy_args(["zero", "zero=nominal"])
    assert parse_policy_args([f"{policy_file}:make_policy"]) == {
        "make_policy": [f"{policy_file}:make_policy"]
    }


def test_an_installed_packages_entry_point_is_a_policy(tmp_path, monkeypatch):
    """A package installed with a `.dist-info` (as pip installs one) registers `my-pd` in the
    group `platoon_env.policies`; the CLI and the API run it by that name."""
    site = tmp_path / "site-packages"
    (site / "pd_package").mkdir(parents=True)
    (site / "pd_package" / "__init__.py").write_text(POLICY_FILE)
    info = site / "pd_package-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: pd-package\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        f"[{ENTRY_POINT_GROUP}]\nmy-pd = pd_package:make_policy\n"
    )
    (info / "RECORD").write_text("")
    monkeypatch.syspath_prepend(str(site))
    assert entry_points()["my-pd"].value == "pd_package:make_policy"
    result = run_benchmark(["my-pd"], suite=SUITE, tasks=["paper"], seeds=1, reps=20, plots=False)
    assert result.results.groups["my-pd"] == ["my-pd"]
    path = os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])
    proc = benchmark_cli("--policies", "nope", env={"PYTHONPATH": path}, timeout=60)
    assert proc.returncode == 2 and "(my-pd)" in proc.stderr, proc.stderr  # listed as installed
    out = tmp_path / "out"
    proc = benchmark_cli("--policies", "my-pd", *V0, "--tasks", "paper", "--n-seeds", "1", "--reps",
                         "20", "--output-dir", str(out), env={"PYTHONPATH": path})  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = read_runs(out / "runs.csv")
    assert [(r["algorithm"], r["policy"]) for r in rows] == [("mrac", "mrac"), ("my-pd", "my-pd")]


# -- the check step ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("no-such-policy", "error: unknown policy 'no-such-policy'"),
        ("{file}:wrong_shape", "fails its check step on task 'paper'"),
        ("{file}:only_six", "fails its check step on task 'random-24'"),
        ("{dir}/missing.py:make", "does not exist"),
    ],
)
def test_a_bad_policy_fails_in_one_line_before_any_episode(policy_file, tmp_path, spec, message):
    out = tmp_path / "out"
    spec = spec.format(file=policy_file, dir=policy_file.parent)
    proc = benchmark_cli("--policies", "zero", f"bad={spec}", *V0, "--tasks", "paper", "random-24",
                         "--output-dir", str(out), timeout=60)  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert not (out / "runs.csv").exists()  # nothing evaluated, nothing to overwrite later


_WITHOUT = """
import importlib.abc, runpy, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in {blocked!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
sys.meta_path.insert(0, Block())
sys.path.insert(0, "scripts")  # as `python scripts/benchmark.py` does
sys.argv = ["scripts/benchmark.py", *{argv!r}]
runpy.run_path("scripts/benchmark.py", run_name="__main__")
"""


@pytest.mark.parametrize("blocked", [{"rliable", "tqdm"}, {"tqdm"}])
def test_a_missing_benchmark_dependency_is_one_line_naming_the_install(tmp_path, blocked):
    argv = [
        "--policies",
        "zero",
        "--suite",
        "PlatoonSuite-v0",
        "--tasks",
        "paper",
        "--output-dir",
        str(tmp_path),
    ]
    code = _WITHOUT.format(blocked=sorted(blocked), argv=argv)
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 2
    names = " and ".join(n for n in ("rliable", "tqdm") if n in blocked)
    assert proc.stderr == (
        f'error: the benchmark needs {names}, not installed: pip install -e ".[benchmark]"\n'
    )
    assert not (tmp_path / "runs.csv").exists()


# -- results survive -----------------------------------------------------------------------------


def test_a_crash_keeps_the_finished_episodes_and_resume_completes_the_same_table(
    policy_file, tmp_path
):
    """The policy raises in its second task: the MRAC's episodes and those of its first task
    stay in runs.csv; a partial file aggregates and says what is missing; --resume runs the
    rest and writes the files of an uninterrupted run, byte for byte."""
    argv = ["--policies", f"pd={policy_file}:make_policy", *V0, "--tasks", "paper", "random",
            "--n-seeds", "2", "--reps", "100"]  # fmt: skip
    crashed, whole = tmp_path / "crashed", tmp_path / "whole"
    proc = benchmark_cli(*argv, "--output-dir", str(crashed), env={"CRASH_AFTER": str(STEPS + 5)})
    assert proc.returncode == 2
    (line,) = proc.stderr.strip().splitlines()
    assert "'pd' run 1" in line and "task 'random'" in line and "the policy crashed" in line
    assert "6 finished episodes" in line and "resume" in line
    rows = read_runs(crashed / "runs.csv")
    assert [(r["algorithm"], r["task"]) for r in rows] == [("mrac", "paper")] * 2 + [
        ("mrac", "random")
    ] * 2 + [("pd", "paper")] * 2  # fmt: skip

    partial = report_runs(crashed / "runs.csv", reps=50, plots=False)
    assert partial.missing == ["pd run 1 (" + f"{policy_file}:make_policy) lacks random (0/2 "
                               "seeds); run left out"]  # fmt: skip
    assert list(partial.aggregated.groups) == ["mrac"]
    assert partial.table.startswith("**Partial results**")

    proc = benchmark_cli(*argv, "--output-dir", str(crashed))
    assert proc.returncode != 0 and "exists: pass resume" in proc.stderr
    proc = benchmark_cli(*argv, "--output-dir", str(crashed), "--resume")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "2 episodes in" in proc.stdout and "(and 6 read back)" in proc.stdout
    proc = benchmark_cli(*argv, "--output-dir", str(whole))
    assert proc.returncode == 0, proc.stderr[-2000:]
    for name in ("runs.csv", "table.md", "table.csv", "marl_eval.json"):
        assert (crashed / name).read_bytes() == (whole / name).read_bytes(), name
    manifests = [json.loads((d / "benchmark.json").read_text()) for d in (crashed, whole)]
    assert manifests[0]["suite_sha256"] == SUITE.content_hash()
    assert manifests[0]["command"].endswith("--resume")  # the last command on that directory
    assert "scripts/benchmark.py" in manifests[1]["command"]
    assert {k: v for k, v in manifests[0].items() if k != "command"} == {
        k: v for k, v in manifests[1].items() if k != "command"
    }


def test_ctrl_c_keeps_the_finished_episodes(policy_file, tmp_path):
    out = tmp_path / "out"
    argv = ["--policies", f"pd={policy_file}:make_policy", *V0, "--tasks", "paper", "random",
            "--n-seeds", "2", "--reps", "50", "--output-dir", str(out)]  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "scripts/benchmark.py", "--no-progress", "--no-plots", *argv],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "SLEEP": "0.002"},  # the policy's tasks take 8 s or more
        # a parent that ignores SIGINT (a background job of a shell) would pass that on
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if (out / "runs.csv").is_file() and len(read_runs(out / "runs.csv")) >= 4:
            break  # the MRAC's episodes are on disk; the policy's are running
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert stderr.strip().splitlines()[-1].startswith("interrupted: the finished episodes")
    assert "Traceback" not in stderr
    kept = read_runs(out / "runs.csv")
    assert 4 <= len(kept) < 8 and {r["algorithm"] for r in kept[:4]} == {"mrac"}
    proc = benchmark_cli(*argv, "--resume")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert len(read_runs(out / "runs.csv")) == 8


def test_resume_refuses_other_policies_and_a_changed_suite(tmp_path):
    out = tmp_path / "out"
    run_benchmark({"zero": "zero"}, suite=SUITE, tasks=["paper"], seeds=1, reps=20, output_dir=out,
                  plots=False)  # fmt: skip
    with pytest.raises(PolicyError, match="'zero' run 1 was 'zero', now 'nominal'"):
        run_benchmark(
            {"zero": "nominal"}, suite=SUITE, tasks=["paper"], seeds=1, output_dir=out, resume=True
        )
    with pytest.raises(ValueError, match="which this benchmark does not ask for"):
        run_benchmark(
            {"zero": "zero"}, suite=SUITE, tasks=["random"], seeds=1, output_dir=out, resume=True
        )
    manifest = json.loads((out / "benchmark.json").read_text())
    (out / "benchmark.json").write_text(json.dumps({**manifest, "suite_sha256": "0" * 64}))
    with pytest.raises(ValueError, match="resume needs the same suite"):
        run_benchmark(
            {"zero": "zero"}, suite=SUITE, tasks=["paper"], seeds=1, output_dir=out, resume=True
        )
    (out / "benchmark.json").write_text(json.dumps(manifest))
    # more seeds than before: only the new ones run, the old rows are read back
    result = run_benchmark({"zero": "zero"}, suite=SUITE, tasks=["paper"], seeds=2, reps=20,
                           output_dir=out, resume=True, plots=False)  # fmt: skip
    assert result.results.evaluated == 2 and result.results.episodes == 4
