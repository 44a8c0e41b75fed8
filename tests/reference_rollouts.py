"""Reference rollouts recorded before a refactor, replayed after it (bitwise).

Every named scenario, the ParallelEnv and the batched env, random actions (episodes that end by
divergence) and the MRAC baseline (episodes that end at a short horizon), across resets and
auto-resets. Each case is summarised by a SHA-256 digest of every array the env returned, in
order, and by the per-step sum of the rewards (to see where two runs part ways).

Regenerate ``tests/data/reference_rollouts.npz`` only on purpose, when the trajectories are meant
to change (and say why in the commit)::

    python tests/reference_rollouts.py             # every case
    python tests/reference_rollouts.py --only-new  # keep the recorded cases, add new ones

:data:`LEGACY` holds the env settings under which the fixtures were recorded wherever a later
default differs, so that the same physics is replayed.
"""

from __future__ import annotations

import hashlib
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

FIXTURE = Path(__file__).resolve().parent / "data" / "reference_rollouts.npz"

#: Settings of the recording where a default changed since: the first release's divergence bound
#: and no termination penalty (the reward of a diverging step floored at float32's lowest).
LEGACY: dict[str, Any] = {
    "divergence_bound": 1e3,
    "termination_penalty": 0.0,
    "error_scale": None,
}

SCENARIOS = ("paper", "paper-estimation", "paper-comm-loss", "paper-dag", "random", "random-size")
STEPS = 350
RANDOM_STEPS = 800  # random actions: every scenario reaches a divergence (termination)
MRAC_HORIZON = 1.5  # s: 150 steps per episode, so that 350 steps cross two resets


class _Digest:
    """SHA-256 over arrays (dtype, shape and bytes) and a per-step reward sum."""

    def __init__(self) -> None:
        self._hash = hashlib.sha256()
        self.reward_sums: list[float] = []

    def add(self, *arrays: Any) -> None:
        for x in arrays:
            x = np.ascontiguousarray(x)
            self._hash.update(f"{x.dtype.str}{x.shape}".encode())
            self._hash.update(x.tobytes())

    def hexdigest(self) -> str:
        return self._hash.hexdigest()


def _parallel_case(
    scenario: str, policy_name: str | None, extra: dict[str, Any] | None = None
) -> _Digest:
    from baselines import make_policy
    from platoon_env import platoon_v0

    kwargs = dict(LEGACY) if extra is None else {}
    kwargs.update(extra or {})
    if policy_name is not None:
        kwargs["horizon"] = MRAC_HORIZON
    env = platoon_v0.parallel_env(scenario=scenario, **kwargs)
    rng = np.random.default_rng(123)
    digest = _Digest()
    policy = None if policy_name is None else make_policy(policy_name)

    def reset(seed: int | None) -> dict:
        obs, infos = env.reset(seed=seed)
        digest.add(*obs.values(), *(i["tracking_error"] for i in infos.values()))
        if policy is not None:
            policy.reset(env, seed=0)
        return obs

    obs = reset(7)
    for _ in range(STEPS if policy is not None else RANDOM_STEPS):
        if not env.agents:
            obs = reset(None)
        if policy is None:
            values = rng.uniform(-1.0, 1.0, size=len(env.agents)).astype(np.float32)
            actions = {a: values[k : k + 1] for k, a in enumerate(env.agents)}
        else:
            actions = policy(obs)
        obs, rewards, terms, truncs, infos = env.step(actions)
        r = np.array(list(rewards.values()), dtype=np.float64)
        digest.add(*obs.values(), r, np.array(list(terms.values())))
        digest.add(np.array(list(truncs.values())))
        digest.add(*(i["tracking_error"] for i in infos.values()))
        digest.add(np.array([i["applied_input"] for i in infos.values()]))
        digest.reward_sums.append(float(r.sum()))
    return digest


def _vector_case(
    scenario: str,
    policy_name: str | None,
    dtype: Any = np.float64,
    autoreset_mode: str = "SameStep",
    extra: dict[str, Any] | None = None,
    batch: int = 3,
) -> _Digest:
    from baselines import make_policy
    from platoon_env.vector_env import PlatoonVectorEnv

    kwargs = dict(LEGACY) if extra is None else {}
    if scenario == "random-size" and extra is None:
        kwargs["n_followers"] = 5
    kwargs.update(extra or {})
    if policy_name is not None:
        kwargs["horizon"] = MRAC_HORIZON
    env = PlatoonVectorEnv(
        batch, scenario=scenario, dtype=dtype, autoreset_mode=autoreset_mode, **kwargs
    )
    rng = np.random.default_rng(321)
    digest = _Digest()
    obs, infos = env.reset(seed=11)
    digest.add(obs, infos["tracking_error"], infos["reset_mask"])
    policy = None
    if policy_name is not None:
        policy = make_policy(policy_name)
        env.reset_policy(policy, seed=list(range(batch)))
    for _ in range(STEPS):
        if policy is None:
            actions = rng.uniform(-1.0, 1.0, size=(batch, env.n_agents, 1)).astype(np.float32)
        else:
            actions = policy.act(obs)
        obs, rewards, terms, truncs, infos = env.step(actions)
        digest.add(obs, rewards, terms, truncs, infos["reset_mask"], infos["tracking_error"])
        digest.add(infos["applied_input"])
        if "final_obs" in infos:
            ended = infos["_final_obs"]
            digest.add(ended, infos["final_obs"][ended])
            digest.add(infos["final_info"]["tracking_error"][ended])
        if policy is not None and infos["reset_mask"].any():
            env.reset_policy(policy, infos["reset_mask"])
        digest.reward_sums.append(float(np.sum(rewards, dtype=np.float64)))
    return digest


def cases() -> Iterator[tuple[str, Callable[[], _Digest]]]:
    """``(name, run)`` of every reference case."""
    for scenario in SCENARIOS:
        yield f"parallel/{scenario}/random", lambda s=scenario: _parallel_case(s, None)
        yield f"parallel/{scenario}/mrac", lambda s=scenario: _parallel_case(s, "mrac")
        yield f"vector/{scenario}/random", lambda s=scenario: _vector_case(s, None)
        yield f"vector/{scenario}/mrac", lambda s=scenario: _vector_case(s, "mrac")
    yield "vector/random/random/float32", lambda: _vector_case("random", None, np.float32)
    yield "vector/paper/mrac/float32", lambda: _vector_case("paper", "mrac", np.float32)
    yield (
        "vector/paper-comm-loss/random/next-step",
        lambda: _vector_case("paper-comm-loss", None, autoreset_mode="NextStep"),
    )
    yield "parallel/oracle", lambda: _parallel_case("random", "oracle")
    yield "parallel/nominal", lambda: _parallel_case("paper-dag", "nominal")
    yield from _later_cases()
    yield from _drawn_cases()


#: Scenarios with the realism effects (recorded with the current defaults, not :data:`LEGACY`).
REALISM_SCENARIOS = ("paper-delay", "random-delay", "paper-noise", "paper-lag", "realistic")
#: Uncertainty families other than the default, and time-varying references, on ``paper``.
FAMILIES = ("none", "saturation", "gaussian", "friction")
REFERENCES = (
    {"kind": "step", "time": 0.5},
    {"kind": "square", "period": 1.0},
    {"kind": "sine", "amplitude": 2.0, "frequency": 0.5},
    {"kind": "multisine"},
    {"kind": "piecewise_linear", "times": (0.0, 0.5, 1.0), "values": (0.0, 1.0, -0.5)},
)
#: A batch large enough for the chunked kernel and the shared leader trajectory.
LARGE_BATCH = 64


def _later_cases() -> Iterator[tuple[str, Callable[[], _Digest]]]:
    """Cases added before the engine was split into plant, channel and observer: the realism
    scenarios, every suite task (with the suite's env settings), the uncertainty families, the
    time-varying references and the large-batch kernels, all with the current defaults."""
    from platoon_env.suite import SUITE_V0

    for scenario in REALISM_SCENARIOS:
        for policy in (None, "mrac"):
            label = policy or "random"
            yield (
                f"parallel/{scenario}/{label}",
                lambda s=scenario, p=policy: _parallel_case(s, p, {}),
            )
            yield (
                f"vector/{scenario}/{label}",
                lambda s=scenario, p=policy: _vector_case(s, p, extra={}),
            )
    tasks = [("", t) for t in SUITE_V0.tasks] + [("training/", t) for t in SUITE_V0.training]
    for part, task in tasks:
        kwargs = SUITE_V0.env_kwargs(task)
        scenario = kwargs.pop("scenario")
        for policy in (None, "mrac"):
            label = policy or "random"
            yield (
                f"suite/{SUITE_V0.name}/{part}{task.name}/{label}",
                lambda s=scenario, k=kwargs, p=policy: _vector_case(s, p, extra=dict(k)),
            )
    for family in FAMILIES:
        yield (
            f"parallel/paper/{family}/random",
            lambda f=family: _parallel_case("paper", None, {"uncertainty": f}),
        )
        yield (
            f"vector/paper/{family}/mrac",
            lambda f=family: _vector_case("paper", "mrac", extra={"uncertainty": f}),
        )
    for reference in REFERENCES:
        kind = reference["kind"]
        yield (
            f"parallel/paper/{kind}/mrac",
            lambda r=reference: _parallel_case("paper", "mrac", {"reference": r}),
        )
        yield (
            f"vector/random/{kind}/random",
            lambda r=reference: _vector_case("random", None, extra={"reference": r}),
        )
    for scenario, extra in (
        ("paper", {}),
        ("random", {}),
        ("paper", {"reference": {"kind": "sine", "amplitude": 2.0, "frequency": 0.5}}),
        ("random", {"uncertainty": "friction"}),
        ("realistic", {}),
    ):
        tag = "-".join(
            str(v.get("kind", v)) if isinstance(v, dict) else str(v) for v in extra.values()
        )
        name = f"vector-{LARGE_BATCH}/{scenario}" + (f"/{tag}" if tag else "")
        for policy in (None, "mrac"):
            yield (
                f"{name}/{policy or 'random'}",
                lambda s=scenario, e=extra, p=policy: _vector_case(
                    s, p, extra=dict(e), batch=LARGE_BATCH
                ),
            )


#: Scenarios that draw initial states and references per episode (every seed its own episode).
DRAWN_SCENARIOS = (
    "paper-drawn",
    "paper-estimation-drawn",
    "paper-lag-drawn",
    "paper-stop-and-go",
    "paper-smooth-drive",
    "random-stop-and-go",
    "random-smooth-drive",
)


def _drawn_cases() -> Iterator[tuple[str, Callable[[], _Digest]]]:
    """The scenarios of drawn initial states and references (current defaults), in the small
    and the large batch (leaders integrated with their platoons, drawn constants in the lagged
    kernels)."""
    for scenario in DRAWN_SCENARIOS:
        for policy in (None, "mrac"):
            label = policy or "random"
            yield (
                f"parallel/{scenario}/{label}",
                lambda s=scenario, p=policy: _parallel_case(s, p, {}),
            )
            yield (
                f"vector/{scenario}/{label}",
                lambda s=scenario, p=policy: _vector_case(s, p, extra={}),
            )
    for scenario in ("paper-lag-drawn", "paper-stop-and-go", "random-smooth-drive"):
        yield (
            f"vector-{LARGE_BATCH}/{scenario}/mrac",
            lambda s=scenario: _vector_case(s, "mrac", extra={}, batch=LARGE_BATCH),
        )


def record(only_new: bool = False) -> dict[str, np.ndarray]:
    """Every case's digest; ``only_new``: keep the recorded fixture's cases as they are and
    record the cases it lacks."""
    out: dict[str, np.ndarray] = {}
    old = dict(np.load(FIXTURE)) if only_new and FIXTURE.exists() else {}
    for name, run in cases():
        if f"{name}:sha256" in old:
            out[f"{name}:sha256"] = old[f"{name}:sha256"]
            out[f"{name}:reward_sums"] = old[f"{name}:reward_sums"]
            continue
        digest = run()
        out[f"{name}:sha256"] = np.array(digest.hexdigest())
        out[f"{name}:reward_sums"] = np.array(digest.reward_sums)
        print(f"{name}: {digest.hexdigest()[:16]}", flush=True)
    return out


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    FIXTURE.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(FIXTURE, **record(only_new="--only-new" in sys.argv))
    print(f"wrote {FIXTURE}")
