"""Convert an SB3-native agent (`model.zip`, `vecnormalize.pkl`) into the safe format.

Loading the SB3-native files unpickles code from them, so the conversion runs only with
`--trust-checkpoint` (once, for files whose source you trust); the result (`agent.json`,
`weights.safetensors`, `agent.md`) loads anywhere without running code:

```bash
python scripts/convert_agent.py runs/<old run> runs/<old run>-safe --trust-checkpoint
```

"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cli
import tyro

try:
    from baselines.rl.cards import README_FILE
    from baselines.rl.checkpoint import save_agent
    from baselines.rl.sb3_policy import MODEL_FILE, load_native
    from baselines.rl.training import write_agent_md
except ModuleNotFoundError as _err:
    cli.missing_dependency(_err)


@dataclass
class Args:
    """Conversion settings."""

    source: tyro.conf.Positional[Path]
    """the SB3-native agent directory (model.zip, vecnormalize.pkl, agent.json)"""
    target: tyro.conf.Positional[Path]
    """where the safe agent goes (may be the source: the native files are then removed)"""
    trust_checkpoint: bool = False
    """required: loading the source unpickles code from its files"""


def main(args: Args) -> Path:
    policy, card, mean, var = load_native(
        args.source, args.source / MODEL_FILE, args.trust_checkpoint
    )
    card = save_agent(args.target, policy, card, mean, var)
    write_agent_md(args.target / README_FILE, args.target.name, card)
    if args.target.resolve() == args.source.resolve():
        for name in (MODEL_FILE, "vecnormalize.pkl"):
            (args.target / name).unlink(missing_ok=True)
    print(f"{args.source} -> {args.target} (safe format)")
    return args.target


if __name__ == "__main__":
    cli.run(main, Args)
