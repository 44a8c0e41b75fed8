"""The benchmark as a library: your policies against the reference on a suite's tasks.

```python
from baselines.benchmark import run_benchmark

result = run_benchmark(
    {"mine": MyPolicy(), "ppo": ["ppo-1", "ppo-2"], "pd": "my_policies.py:make_pd"},
    tasks=["paper-drawn", "random"],
    seeds=3,
    output_dir="outputs/mine",
)
print(result.table)
```

Modules, one concept each: [`policies`][baselines.benchmark.policies] (what a policy spec
names, entry points, groups of runs), [`adapters`][baselines.benchmark.adapters] (functions,
SB3 models and TorchRL modules as policies), [`runner`][baselines.benchmark.runner] (the check
step, the evaluation, the report), [`results`][baselines.benchmark.results] (episodes in memory
and in `runs.csv`, resume), [`aggregation`][baselines.benchmark.aggregation] (`rliable`),
[`tables`][baselines.benchmark.tables] (the tables, marl-eval's JSON) and
[`plots`][baselines.benchmark.plots]. The score itself is the suite's
([`platoon_env.scoring`][platoon_env.scoring]). `scripts/benchmark.py` is the command line.
"""

from baselines.benchmark.adapters import (
    CallablePolicy,
    SB3ModelPolicy,
    TorchRLPolicy,
    as_policy,
)
from baselines.benchmark.policies import ENTRY_POINT_GROUP, PolicyError, resolve_policies
from baselines.benchmark.results import Results, load_runs
from baselines.benchmark.runner import (
    BenchmarkResult,
    evaluate_task,
    report,
    report_runs,
    run_benchmark,
)

__all__ = [
    "ENTRY_POINT_GROUP",
    "BenchmarkResult",
    "CallablePolicy",
    "PolicyError",
    "Results",
    "SB3ModelPolicy",
    "TorchRLPolicy",
    "as_policy",
    "evaluate_task",
    "load_runs",
    "report",
    "report_runs",
    "resolve_policies",
    "run_benchmark",
]
