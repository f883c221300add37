"""Which training set-ups `endowam-speed --train` measures on a CPU (the run itself is a command)."""

from __future__ import annotations

import dataclasses

import pytest

from lerobot_endowam.benchmark import train_speed
from lerobot_endowam.policies.endowam import modeling_endowam


@pytest.mark.parametrize(("bf16", "last"), [(True, "fast"), (False, "compiled")])
def test_bfloat16_set_ups_only_where_the_cpu_has_bfloat16_arithmetic(monkeypatch, bf16, last):
    monkeypatch.setattr(modeling_endowam, "cpu_has_bfloat16", lambda: bf16)
    names = train_speed.default_setups()
    assert names[0] == "before" and names[-1] == last  # the printed ratio is the best here over before
    assert all(n in train_speed.SETUPS for n in names)
    assert any(train_speed.SETUPS[n].amp for n in names) == bf16


def test_before_runs_the_old_code_path_and_fast_old_differs_from_fast_only_in_it():
    before, fast, old = (train_speed.SETUPS[n] for n in ("before", "fast", "fast_old"))
    assert not before.frame_modulation and not before.fused_adamw
    assert fast.frame_modulation and fast.fused_adamw
    assert old == dataclasses.replace(fast, name="fast_old", frame_modulation=False, fused_adamw=False)
    # Every set-up field the speed tool sets is a config field it would otherwise take from the recipe.
    assert not set(train_speed.SETUP_FIELDS) & set(train_speed.recipe_policy_fields())
