"""Which policies a benchmark runs: names, files, modules, installed packages and objects,
resolved to runs of algorithms before any episode.

A benchmark compares *algorithms* (labels); each has one or more independent *runs* (e.g. the
training seeds of one method). A run is named by a spec:

- `mrac`, `ppo-1`, `sb3:runs/my_run`, `rllib:...`: a name of the policy registry
  ([`make_policy`][baselines.registry.make_policy]);
- `path/to/file.py:attr`: `attr` of a Python file (anywhere: it is loaded as a module);
- `package.module:attr`: `attr` of an importable module;
- the name of an installed package's entry point of the group `platoon_env.policies`.

`attr` (and an entry point's object) is a factory with no arguments (a function or a
`PlatoonPolicy` class), a `PlatoonPolicy` instance, or a function on batched observations; see
[`baselines.benchmark.adapters`][baselines.benchmark.adapters]. **A policy file or module is
code and runs when it is loaded**: name only files you trust (checkpoints are another matter:
the registry loads them without running code, see the security docs).

A package registers its policies for every benchmark on the machine in its `pyproject.toml`:

```toml
[project.entry-points."platoon_env.policies"]
my-pd = "my_package.policies:make_pd"
```

On the command line (`--policies`), entries are `SPEC` (its own label: the name, or `attr`),
`LABEL=SPEC,SPEC,...` (several runs under one label), `LABEL=DIRECTORY/` (every agent
directory with an `agent.json` in it, as `sb3:` runs) and `shipped` (every group of shipped
agents, `agents/<algo>-<k>` under `<algo>`). The reference policy (the score's normalizer,
[`REFERENCE_POLICY`][platoon_env.scoring.REFERENCE_POLICY]) is always run first.
"""

from __future__ import annotations

import importlib
import importlib.util
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

from baselines.benchmark.adapters import as_policy
from baselines.policy import PlatoonPolicy
from platoon_env.scoring import REFERENCE_POLICY

ENTRY_POINT_GROUP = "platoon_env.policies"
"""The entry-point group of installed packages' policies."""

_IDENTIFIER = r"[A-Za-z_]\w*"
_MODULE_SPEC = re.compile(rf"{_IDENTIFIER}(\.{_IDENTIFIER})*:{_IDENTIFIER}(\.{_IDENTIFIER})*")


SEEDED_CONTROLLERS = (
    "mrac",
    "mrac-paper",
    "mrac-sigma",
    "mrac-emod",
    "mrac-projection",
    "mrac-deadzone",
    "mrac-robust",
    "mrac-lag",
    "mrac-lag-robust",
)
"""Registry controllers whose policy seed draws their initial network weights (the MRAC and its
variants with a network): a suite with `seeded_runs = k` runs each of them `k` times, one
policy seed stream per run ([`Suite.policy_seeds`][platoon_env.suite.Suite]), so that they
stand in the aggregates like an algorithm with `k` runs. `mrac-no-nn`, `nominal`, `oracle` and
`zero` are deterministic (one run)."""


class PolicyError(ValueError):
    """A policy that cannot be resolved, made or run; the message names it and why."""


@dataclass(frozen=True)
class PolicyRun:
    """One run of one algorithm.

    Attributes
    ----------
    label
        The algorithm (a column of the tables).
    run
        Its index among the label's runs, from 1.
    name
        What `runs.csv` records as its policy: the spec, or a description of an object.
    make
        A new (or the given) policy; raises
        [`PolicyError`][baselines.benchmark.policies.PolicyError].
    """

    label: str
    run: int
    name: str
    make: Callable[[], PlatoonPolicy]

    @property
    def title(self) -> str:
        return f"{self.label!r} run {self.run} ({self.name})"


# -- one spec ------------------------------------------------------------------------------------


def _registry_names() -> tuple[set[str], tuple[str, ...]]:
    from baselines import available_policies

    names = available_policies()
    prefixes = tuple(n[: -len("...")] for n in names if n.endswith("..."))
    return {n for n in names if not n.endswith("...")}, prefixes


def entry_points() -> dict[str, metadata.EntryPoint]:
    """The installed packages' policies (group `platoon_env.policies`) by name."""
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def load_file_attribute(path: str | Path, attribute: str) -> Any:
    """`attribute` of the Python file `path`, loaded as a module of its own (it runs)."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise PolicyError(f"policy file {path} does not exist")
    module_name = f"_platoon_policy_{abs(hash(str(path.resolve())))}"
    spec = importlib.util.spec_from_file_location(module_name, path)
    if spec is None or spec.loader is None:
        raise PolicyError(f"{path} cannot be loaded as a Python module")
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module  # dataclasses and pickling look their module up here
    try:
        spec.loader.exec_module(module)
    except Exception as err:
        del sys.modules[module_name]
        raise PolicyError(f"loading {path} failed: {type(err).__name__}: {err}") from err
    return _attribute(module, attribute, str(path))


def load_module_attribute(module_name: str, attribute: str) -> Any:
    """`attribute` of the importable module `module_name`."""
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name is not None and module_name.startswith(err.name):
            raise PolicyError(f"no module {module_name!r} (is its package installed?)") from err
        raise PolicyError(f"importing {module_name} failed: {err}") from err
    except Exception as err:
        raise PolicyError(f"importing {module_name} failed: {type(err).__name__}: {err}") from err
    return _attribute(module, attribute, module_name)


def _attribute(module: Any, attribute: str, where: str) -> Any:
    obj = module
    for part in attribute.split("."):
        if not hasattr(obj, part):
            public = sorted(
                n for n, v in vars(module).items() if not n.startswith("_") and callable(v)
            )
            raise PolicyError(f"{where} has no {attribute!r}; it defines {public}")
        obj = getattr(obj, part)
    return obj


def spec_kind(spec: str) -> str:
    """How a spec string is resolved: `registry`, `entry point`, `file` or `module`
    ([`PolicyError`][baselines.benchmark.policies.PolicyError] naming the valid forms for an
    unknown one)."""
    names, prefixes = _registry_names()
    if spec in names or spec.startswith(prefixes):
        return "registry"
    if spec in entry_points():
        return "entry point"
    target, sep, _ = spec.rpartition(":")
    if sep and target.endswith(".py"):
        return "file"
    if _MODULE_SPEC.fullmatch(spec):
        return "module"
    installed = ", ".join(sorted(entry_points())) or "none installed"
    registry = ", ".join([*compact(names), *(p + "..." for p in prefixes)])
    raise PolicyError(
        f"unknown policy {spec!r}: give a registry name ({registry}), path/to/file.py:factory, "
        f"package.module:factory, or an entry point of {ENTRY_POINT_GROUP!r} ({installed})"
    )


def compact(names: set[str] | list[str]) -> list[str]:
    """Names sorted, runs `<algo>-1 .. <algo>-k` written `<algo>-1..k`."""
    runs: dict[str, list[int]] = {}
    alone = []
    for name in names:
        match = re.fullmatch(r"(.+)-(\d+)", name)
        if match:
            runs.setdefault(match.group(1), []).append(int(match.group(2)))
        else:
            alone.append(name)
    for algo, ks in runs.items():
        ks.sort()
        if len(ks) > 1 and ks == list(range(ks[0], ks[0] + len(ks))):
            alone.append(f"{algo}-{ks[0]}..{ks[-1]}")
        else:
            alone += [f"{algo}-{k}" for k in ks]
    return sorted(alone, key=_natural)


def spec_factory(spec: str, trust_checkpoint: bool = False) -> Callable[[], PlatoonPolicy]:
    """A function that makes the policy of `spec` (checked now: the name or file resolves)."""
    kind = spec_kind(spec)
    if kind == "registry":
        from baselines import make_policy

        pickled = spec.startswith(("sb3:", "rllib:"))  # the names that take the keyword
        trusted = {"trust_checkpoint": True} if trust_checkpoint and pickled else {}
        return lambda: make_policy(spec, **trusted)
    if kind == "entry point":
        try:
            obj = entry_points()[spec].load()
        except Exception as err:
            raise PolicyError(
                f"loading entry point {spec!r} ({entry_points()[spec].value}) failed: "
                f"{type(err).__name__}: {err}"
            ) from err
    else:
        target, _, attribute = spec.rpartition(":")
        if kind == "file":
            obj = load_file_attribute(target, attribute)
        else:
            obj = load_module_attribute(target, attribute)
    return object_factory(obj, spec)


def object_factory(obj: Any, name: str) -> Callable[[], PlatoonPolicy]:
    """A function that makes a policy of a Python object (a factory is called each time, an
    instance returned as it is), through [`as_policy`][baselines.benchmark.adapters.as_policy]."""

    def make() -> PlatoonPolicy:
        return as_policy(obj, name)

    return make


def describe(obj: Any) -> str:
    """What `runs.csv` calls a policy given as an object."""
    kind = getattr(obj, "__qualname__", None) or type(obj).__qualname__
    module = getattr(obj, "__module__", None) or type(obj).__module__
    return f"python:{module}.{kind}"


# -- groups --------------------------------------------------------------------------------------


def _natural(name: str) -> list[Any]:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def shipped_groups() -> dict[str, list[str]]:
    """Shipped agents named `<algo>-<k>` grouped under `<algo>` (others alone)."""
    from baselines.rl.cards import shipped_agents

    groups: dict[str, list[str]] = {}
    for name in sorted(shipped_agents(), key=_natural):
        match = re.fullmatch(r"(.+)-(\d+)", name)
        groups.setdefault(match.group(1) if match else name, []).append(name)
    return groups


def _default_label(spec: str) -> str:
    kind = spec_kind(spec)
    if kind in ("file", "module"):
        return spec.rpartition(":")[2].rpartition(".")[2]
    return spec


def parse_policy_args(entries: Sequence[str]) -> dict[str, list[str]]:
    """`--policies` entries to `{label: [spec of each run]}` (see the module docs)."""
    groups: dict[str, list[str]] = {}
    for entry in entries:
        if entry == "shipped":
            for label, runs in shipped_groups().items():
                _add(groups, label, runs)
            continue
        label, sep, rest = entry.partition("=")
        if not sep:
            _add(groups, _default_label(entry), [entry])
            continue
        if not label or not rest:
            raise PolicyError(
                f"a policy group is LABEL=SPEC[,SPEC...] or LABEL=DIRECTORY/, got {entry!r}"
            )
        if rest.endswith("/"):
            directory = Path(rest).expanduser()
            if not directory.is_dir():
                raise PolicyError(f"{entry!r}: no directory {directory}")
            runs = [
                f"sb3:{d}" for d in sorted(directory.iterdir(), key=lambda p: _natural(p.name))
                if (d / "agent.json").is_file()
            ]  # fmt: skip
            if not runs:
                raise PolicyError(f"{entry!r}: {directory} holds no agent directory (agent.json)")
        else:
            runs = [r for r in rest.split(",") if r]
        _add(groups, label, runs)
    return groups


def _add(groups: dict[str, Any], label: str, runs: Any) -> None:
    if label in groups:
        raise PolicyError(f"policy label {label!r} appears twice")
    groups[label] = runs


def resolve_policies(
    policies: Mapping[str, Any] | Sequence[str],
    trust_checkpoint: bool = False,
    seeded_runs: int = 1,
) -> list[PolicyRun]:
    """Every run of every algorithm, the reference first, each resolved (a name found, a file
    loaded) but not yet made.

    Parameters
    ----------
    policies
        `{label: policy}` where a policy is a spec string, an object (see
        [`baselines.benchmark.adapters`][baselines.benchmark.adapters]) or a list of those
        (the runs of one algorithm); or the `--policies` entries of the command line.
    trust_checkpoint
        Let `sb3:` / `rllib:` names load checkpoints with pickles (only files you trust).
    seeded_runs
        Runs of a seeded controller ([`SEEDED_CONTROLLERS`][baselines.benchmark.policies])
        named alone (the reference included); a list of runs is kept as given.
    """
    if isinstance(policies, str):
        raise PolicyError(f"policies must be a mapping or a list of specs, got {policies!r}")
    if not isinstance(policies, Mapping):
        policies = parse_policy_args(list(policies))
    groups: dict[str, list[Any]] = {REFERENCE_POLICY: [REFERENCE_POLICY] * seeded_runs}
    for label, value in policies.items():
        if not isinstance(label, str) or not label:
            raise PolicyError(f"a policy label is a non-empty string, got {label!r}")
        runs = list(value) if isinstance(value, (list, tuple)) else [value]
        if not runs:
            raise PolicyError(f"policy {label!r} has no runs")
        if len(runs) == 1 and runs[0] in SEEDED_CONTROLLERS:
            runs *= seeded_runs
        if label == REFERENCE_POLICY:
            if any(r != REFERENCE_POLICY for r in runs):
                raise PolicyError(
                    f"the label {REFERENCE_POLICY!r} is the reference policy (always run): "
                    "give yours another label"
                )
            continue
        groups[label] = runs
    resolved = []
    for label, runs in groups.items():
        for k, value in enumerate(runs, start=1):
            if isinstance(value, str):
                name, make = value, spec_factory(value, trust_checkpoint)
            else:
                name, make = describe(value), object_factory(value, label)
            resolved.append(PolicyRun(label, k, name, _checked(make, label, k, name)))
    return resolved


def _checked(make: Callable[[], PlatoonPolicy], label: str, run: int, name: str):
    """`make` with its failures as one-line
    [`PolicyError`][baselines.benchmark.policies.PolicyError]s (a missing optional dependency
    stays a `ModuleNotFoundError`)."""

    def checked() -> PlatoonPolicy:
        try:
            return make()
        except (PolicyError, ModuleNotFoundError):
            raise
        except Exception as err:
            raise PolicyError(
                f"making policy {label!r} run {run} ({name}) failed: {type(err).__name__}: {err}"
            ) from err

    return checked
