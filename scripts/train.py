"""Train a parameter-shared RL agent on the platoon with stable-baselines3 (PPO, SAC, TD3, and
sb3-contrib's RecurrentPPO): the command line of `baselines.rl.training`.

Examples:

```text
python scripts/train.py --algo ppo --suite PlatoonSuite-v1 --seed 1
python scripts/train.py --algo sac --env.scenario random --total-timesteps 500000
python scripts/train.py --algo ppo --residual --env.scenario paper
python scripts/train.py --resume-from runs/<run>      # after Ctrl-C: continue it
tensorboard --logdir runs
```

Output (`runs/<run_name>/`): the agent in the safe format (`agent.json`,
`weights.safetensors`, `agent.md`: `baselines.rl.cards`), `resume/` (optimizer,
normalization statistics, step counter, random generators, the env's episodes, replay buffer),
`status.json` (progress), `checkpoints/step_<n>/` (agents, loadable with `sb3:`),
`eval.jsonl` and the TensorBoard events. Ctrl-C or SIGTERM stops the run at the next rollout
boundary and saves all of it, the card saying it was interrupted and at which step;
`--resume-from` continues it as if it had never stopped. `--save-to agents/<name>` also
copies the final agent there.
"""

from __future__ import annotations

import cli

try:
    from baselines.rl.training import Args, main
except ModuleNotFoundError as _err:
    cli.missing_dependency(_err)

__all__ = ["Args", "main"]

if __name__ == "__main__":
    cli.run(main, Args)
