"""Learning curves of training runs on one plot, with the MRAC's return as a reference line.

Reads `curve.csv` files of `scripts/train_torchrl.py` and `progress.jsonl` files of
`scripts/train_rllib.py` (run with `--eval-every`), or the CSVs this script writes
(`--save-csv`): columns `agent_steps`, `train_agent_return` (the mean return per follower
of the training episodes of an iteration, stochastic actions) and, where evaluated,
`eval_agent_return`, `eval_tracking_iae`, `eval_diverged` (the deterministic policy on
the full episode, `baselines.rl.curves.evaluate_episode`).

Two panels over agent-steps: the training return and the deterministic evaluation return (a
cross where the evaluation episode diverged), on a symmetric-log axis (a diverging episode
returns about -2e3, the termination penalty; the MRAC about -5). The MRAC's return on the
same episode is computed here and drawn as a horizontal line.

Example:

```text
python scripts/plot_learning_curves.py docs/data/torchrl_ippo_paper.csv \
    docs/data/rllib_ppo_paper.csv --labels "TorchRL IPPO" "RLlib PPO" \
    --out docs/img/learning_curves.png
```

"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cli
import numpy as np
import tyro

COLUMNS = (
    "agent_steps",
    "train_agent_return",
    "eval_agent_return",
    "eval_tracking_iae",
    "eval_diverged",
)
"""The columns of a curve (NaN where an iteration was not evaluated)."""

_RLLIB_NAMES = {"train_agent_return": "agent_return_mean"}


@dataclass
class Args:
    curves: tyro.conf.Positional[tuple[str, ...]]
    """curve files (.csv of train_torchrl.py or of --save-csv, progress.jsonl of train_rllib.py)"""
    labels: tuple[str, ...] = ()
    """one label per curve (default: the file names)"""
    out: str = "docs/img/learning_curves.png"
    """the figure"""
    scenario: str = "paper"
    """scenario of the MRAC reference line"""
    save_csv: tuple[str, ...] = field(default_factory=tuple)
    """write each curve with the common columns to these CSV paths (one per curve)"""


def _number(value: object) -> float:
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan


def load_curve(path: str | Path) -> dict[str, np.ndarray]:
    """The `COLUMNS` of a curve file as float arrays (NaN where missing); a
    `ValueError` for a file that is not a curve (no row with an agent-step count)."""
    path = Path(path)
    if path.suffix == ".jsonl":
        try:
            rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        except json.JSONDecodeError as err:
            raise ValueError(f"{path} is not a JSON-lines curve: {err}") from None
        if not all(isinstance(r, dict) for r in rows):
            raise ValueError(f"{path} is not a JSON-lines curve: a line is not an object")
    else:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
    steps = [_number(r.get("agent_steps", "")) for r in rows]
    if not rows or all(math.isnan(x) for x in steps):
        raise ValueError(
            f"{path} is not a learning curve: no agent_steps column with numbers "
            "(give the curve.csv of train_torchrl.py or the progress.jsonl of train_rllib.py)"
        )
    return {
        c: np.array([_number(r.get(c, r.get(_RLLIB_NAMES.get(c, ""), ""))) for r in rows])
        for c in COLUMNS
    }


def save_curve(curve: dict[str, np.ndarray], path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(COLUMNS)
        for row in zip(*(curve[c] for c in COLUMNS)):
            writer.writerow(["" if math.isnan(v) else f"{v:.6g}" for v in row])


def mrac_return(scenario: str) -> float:
    from baselines import make_policy
    from baselines.rl.curves import evaluate_episode
    from baselines.rl.env_options import EnvOptions

    return evaluate_episode(make_policy("mrac"), EnvOptions(scenario=scenario))["agent_return"]


def plot(curves: list[dict[str, np.ndarray]], labels: list[str], reference: float, out: str):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for k, (curve, label) in enumerate(zip(curves, labels)):
        color = f"C{k}"
        x = curve["agent_steps"]
        axes[0].plot(x, curve["train_agent_return"], color=color, label=label)
        evaluated = ~np.isnan(curve["eval_agent_return"])
        xe, ye = x[evaluated], curve["eval_agent_return"][evaluated]
        diverged = curve["eval_diverged"][evaluated] > 0
        axes[1].plot(xe, ye, color=color, marker=".", label=label)
        axes[1].plot(xe[diverged], ye[diverged], "x", color=color, markersize=7)
    titles = (
        "training episodes (stochastic actions)",
        "deterministic policy, 40 s episode (x: diverged)",
    )
    for ax, title in zip(axes, titles):
        ax.axhline(reference, color="k", linestyle="--", label=f"MRAC ({reference:.3g})")
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_ylim(-1e4, -1.0)  # every return is negative: higher is better
        ax.set_xlabel("agent-steps")
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="major", alpha=0.3)
    axes[0].set_ylabel("return per follower (symlog)")
    axes[1].legend(loc="upper left", fontsize=9)
    fig.suptitle("PPO on platoon_v0, scenario paper (the env's reward)")
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(args: Args) -> None:
    if not args.curves:
        raise ValueError("give at least one curve.csv")
    labels = list(args.labels) or [Path(c).parent.name or Path(c).stem for c in args.curves]
    if len(labels) != len(args.curves):
        raise ValueError("--labels needs one label per curve")
    if args.save_csv and len(args.save_csv) != len(args.curves):
        raise ValueError("--save-csv needs one path per curve")
    curves = [load_curve(c) for c in args.curves]
    for curve, path in zip(curves, args.save_csv):
        save_curve(curve, path)
    reference = mrac_return(args.scenario)
    plot(curves, labels, reference, args.out)
    for curve, label in zip(curves, labels):
        evaluated = ~np.isnan(curve["eval_agent_return"])
        last = {c: curve[c][evaluated][-1] for c in COLUMNS} if evaluated.any() else {}
        print(f"{label}: {len(curve['agent_steps'])} iterations, last evaluation {last}")
    print(f"MRAC return per follower {reference:.4g}; wrote {args.out}")


if __name__ == "__main__":
    cli.run(main, Args)
