"""A loaded file never runs code: crafted pickles in an agent directory stay inert unless the
user opts in (``trust_checkpoint``), and then only after a warning; shipped agents are those of
the manifest, their files checked against it."""

from __future__ import annotations

import base64
import json
import pickle
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from baselines import make_policy
from baselines.rl import cards
from baselines.rl.cards import TrustedCheckpointWarning, UntrustedCheckpointError

ROOT = Path(__file__).resolve().parents[1]


class _Payload:
    """Unpickling this runs ``code`` (as a crafted checkpoint would)."""

    def __init__(self, code: str):
        self.code = code

    def __reduce__(self):
        return (exec, (self.code,))


def _crafted_run(directory: Path, marker: Path) -> Path:
    """An SB3-native run directory whose model.zip and vecnormalize.pkl unpickle code that
    creates ``marker``."""
    from stable_baselines3 import PPO

    from baselines.rl.env_options import EnvOptions
    from baselines.rl.sb3_adapter import make_vec_env

    directory.mkdir(parents=True)
    options = EnvOptions(scenario="paper", action_repeat=10, horizon=0.5)
    model = PPO("MlpPolicy", make_vec_env(options, 1), n_steps=8, batch_size=8, device="cpu")
    model.save(directory / "model.zip")
    code = f"open({str(marker)!r}, 'w').write('ran')"
    payload = base64.b64encode(pickle.dumps(_Payload(code))).decode()
    with zipfile.ZipFile(directory / "model.zip") as zf:
        entries = {name: zf.read(name) for name in zf.namelist()}
    data = json.loads(entries["data"])
    data["learning_rate"] = {":type:": "<class 'function'>", ":serialized:": payload}
    entries["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(directory / "model.zip", "w") as zf:
        for name, blob in entries.items():
            zf.writestr(name, blob)
    (directory / "vecnormalize.pkl").write_bytes(pickle.dumps(_Payload(code)))
    card = {"algo": "ppo", "env": options.to_dict(), "residual": None}
    (directory / "agent.json").write_text(json.dumps(card))
    return directory


@pytest.fixture
def crafted(tmp_path):
    marker = tmp_path / "marker"
    return _crafted_run(tmp_path / "run", marker), marker


def test_crafted_checkpoint_does_not_run_by_default(crafted):
    run, marker = crafted
    with pytest.raises(UntrustedCheckpointError, match="trust_checkpoint=True"):
        make_policy(f"sb3:{run}")
    assert not marker.exists()


def test_crafted_checkpoint_runs_only_with_the_opt_in_after_the_warning(crafted):
    run, marker = crafted
    with pytest.warns(TrustedCheckpointWarning, match="arbitrary code") as caught:
        try:
            make_policy(f"sb3:{run}", trust_checkpoint=True)
        except Exception:  # the payload replaced a field: the load may fail after running it
            pass
    assert caught and marker.exists()  # it did run: that is what trusting means


def test_scripts_refuse_crafted_checkpoints_in_one_line(crafted):
    run, marker = crafted
    argv = ["--policy", f"sb3:{run}", "--horizon", "0.2", "--output-dir", str(run.parent)]
    out = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "rollout.py"), *argv],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "--trust-checkpoint" in lines[0]
    assert not marker.exists()


def test_safe_agent_never_opens_pickles_beside_it(crafted, tmp_path):
    """A safe agent directory with crafted pickles dropped beside it loads from its card and
    weights only."""
    run, marker = crafted
    safe = tmp_path / "safe"
    shutil.copytree(cards.AGENTS_DIR / "ppo-1", safe)
    for name in ("model.zip", "vecnormalize.pkl"):
        shutil.copy2(run / name, safe / name)
    policy = make_policy(f"sb3:{safe}")
    assert policy.card.algo == "ppo" and not marker.exists()


def test_a_card_cannot_chain_to_another_learned_agent(tmp_path):
    safe = tmp_path / "residual"
    shutil.copytree(cards.AGENTS_DIR / "residual-ppo-1", safe)
    card = json.loads((safe / "agent.json").read_text())
    card["residual"]["base"] = "sb3:/somewhere/else"
    (safe / "agent.json").write_text(json.dumps(card))
    with pytest.raises(ValueError, match="base must be a controller"):
        make_policy(f"sb3:{safe}")


def test_tampered_weights_fail_their_hash(tmp_path):
    safe = tmp_path / "agent"
    shutil.copytree(cards.AGENTS_DIR / "ppo-1", safe)
    blob = bytearray((safe / "weights.safetensors").read_bytes())
    blob[-1] ^= 1
    (safe / "weights.safetensors").write_bytes(bytes(blob))
    with pytest.raises(ValueError, match="SHA-256"):
        make_policy(f"sb3:{safe}")


def test_shipped_agents_come_from_the_manifest_only(tmp_path, monkeypatch):
    agents = tmp_path / "agents"
    shutil.copytree(cards.AGENTS_DIR / "ppo-1", agents / "ppo-1")
    shutil.copytree(cards.AGENTS_DIR / "ppo-1", agents / "dropped-in")  # not in the manifest
    monkeypatch.setattr(cards, "AGENTS_DIR", agents)
    monkeypatch.setattr(cards, "MANIFEST", agents / "manifest.json")
    cards.write_manifest(["ppo-1"])
    assert cards.shipped_agents() == ["ppo-1"]
    assert cards.verify_shipped("ppo-1") == agents / "ppo-1"
    with pytest.raises(ValueError, match="no shipped agent"):
        cards.verify_shipped("dropped-in")
    card = agents / "ppo-1" / "agent.json"
    card.write_text(card.read_text().replace('"seed": 1', '"seed": 2'))
    with pytest.raises(ValueError, match=r"does not match agents/manifest\.json"):
        cards.verify_shipped("ppo-1")


def test_rllib_checkpoints_need_the_opt_in(tmp_path):
    pytest.importorskip("ray")
    checkpoint = tmp_path / "ckpt"
    (checkpoint / "learner_group" / "learner" / "rl_module").mkdir(parents=True)
    with pytest.raises(UntrustedCheckpointError, match="RLlib checkpoints hold pickles"):
        make_policy(f"rllib:{checkpoint}")
