"""Output names say what made them (`platoon_env.outputs`), and existing files are refused."""

from __future__ import annotations

import pytest

from platoon_env.outputs import MAX_NAME, check_new, output_stem

PARTS = ["rollout", "paper", "mrac", "seed0"]


def test_defaults_give_the_plain_name_and_every_setting_shows():
    assert output_stem(PARTS) == "rollout_paper_mrac_seed0"
    assert output_stem(PARTS, {}) == "rollout_paper_mrac_seed0"
    stem = output_stem(PARTS, {"u_max": 100, "horizon": 10.0, "comm_delay": (2, 5)})
    assert stem == "rollout_paper_mrac_seed0_comm_delay=2,5_horizon=10.0_u_max=100"


@pytest.mark.parametrize(
    "a, b",
    [
        ({}, {"horizon": 10.0}),
        ({"horizon": 10.0}, {"horizon": 40.0}),
        ({"horizon": 10.0}, {"horizon": 10.0, "u_max": 100}),
        ({"policy.gamma": 0.3}, {"gamma": 0.3}),
        ({"reference": {"kind": "sine"}}, {"reference": {"kind": "step"}}),
        ({"graph": "a/b"}, {"graph": "a:b"}),  # the same once made safe: the hash tells apart
        ({"comm_delay": (2, 5)}, {"comm_delay": "2,5"}),  # a list and a string with a comma
        ({"x": "a" * 200}, {"x": "a" * 201}),  # cut short: the hash tells apart
    ],
)
def test_different_settings_give_different_names(a, b):
    assert output_stem(PARTS, a) != output_stem(PARTS, b)


def test_names_are_safe_and_bounded():
    stem = output_stem(["rollout", "paper", "sb3:runs/ppo 1", "seed0"], {"reference": {"k": 1}})
    assert all(c.isalnum() or c in "_.,+=-" for c in stem), stem
    assert output_stem(PARTS, {"x": "a" * 500}).__len__() <= MAX_NAME
    # the same settings in another order: the same name
    assert output_stem(PARTS, {"a": 1, "b": 2}) == output_stem(PARTS, {"b": 2, "a": 1})


def test_existing_files_are_refused_unless_overwrite(tmp_path):
    new, old = tmp_path / "new.json", tmp_path / "old.png"
    old.write_text("x")
    check_new([new])  # nothing there: fine
    with pytest.raises(ValueError, match=r"old\.png already exists: pass --overwrite"):
        check_new([new, old])
    check_new([new, old], overwrite=True)
