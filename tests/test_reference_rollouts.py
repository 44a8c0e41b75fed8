"""Every trajectory is the one recorded before the engine refactor, bitwise.

The fixtures (``tests/data/reference_rollouts.npz``) were written by
``python tests/reference_rollouts.py`` on the commit before the single engine; see that module
for what each case runs.
"""

from __future__ import annotations

import numpy as np
import pytest
from reference_rollouts import FIXTURE, cases

_REFERENCE = dict(np.load(FIXTURE))
_CASES = dict(cases())


def test_fixture_lists_every_case() -> None:
    recorded = {key.split(":")[0] for key in _REFERENCE}
    assert recorded == set(_CASES)


@pytest.mark.parametrize("name", sorted(_CASES))
def test_rollout_is_bitwise_the_recorded_one(name: str) -> None:
    digest = _CASES[name]()
    sums = np.array(digest.reward_sums)
    expected_sums = _REFERENCE[f"{name}:reward_sums"]
    if sums.tobytes() != expected_sums.tobytes():
        k = int(
            np.flatnonzero(~((sums == expected_sums) | (np.isnan(sums) & np.isnan(expected_sums))))[
                0
            ]
        )
        raise AssertionError(
            f"{name}: the reward sums first differ at step {k}: {sums[k]!r} != {expected_sums[k]!r}"
        )
    assert digest.hexdigest() == str(_REFERENCE[f"{name}:sha256"]), (
        f"{name}: rewards agree but some returned array differs"
    )
