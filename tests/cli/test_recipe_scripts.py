"""scripts/recipe_lib.sh's `ship`, run by bash as the recipe scripts source it."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

LIB = Path(__file__).resolve().parents[2] / "scripts" / "recipe_lib.sh"


def _ship(final: Path, dest: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "-c", f'source "{LIB}"; ship "$1" "$2" RECIPE_SHIP; echo "rc=$?"', "ship",
                           str(final), str(dest)], capture_output=True, text=True, timeout=60)  # fmt: skip


def _checkpoint(root: Path, weights: bytes) -> Path:
    final = root / "pretrained_model"
    final.mkdir(parents=True)
    for name in ("config.json", "train_config.json", "policy_preprocessor.json", "policy_postprocessor.json"):
        (final / name).write_text("{}")
    (final / "model.safetensors").write_bytes(weights)
    (final / "endowam_recipe.json").write_text('{"steps": 6}')  # the card, written before shipping
    (root / "training_state").mkdir()  # beside pretrained_model in a lerobot-train checkpoint: never shipped
    return final


def test_ship_copies_the_weights_with_their_card_once_and_refuses_other_weights(tmp_path):
    final, dest = _checkpoint(tmp_path / "run", b"weights"), tmp_path / "ship"
    res = _ship(final, dest)
    assert res.returncode == 0 and "rc=0" in res.stdout, res.stderr
    assert sorted(p.name for p in dest.iterdir()) == sorted(p.name for p in final.iterdir())
    assert (dest / "endowam_recipe.json").read_text() == '{"steps": 6}'
    again = _ship(final, dest)  # the same weights: nothing to do (the scripts stop there)
    assert "rc=1" in again.stdout and "already holds these weights" in again.stdout
    other = _checkpoint(tmp_path / "other", b"other weights")
    res = _ship(other, dest)
    assert res.returncode == 1 and "already holds another checkpoint" in res.stderr
    assert (dest / "model.safetensors").read_bytes() == b"weights"  # nothing overwritten


def test_recipe_card_once_leaves_an_existing_card_alone(tmp_path):
    """A rerun finds the card of the run's first completion and keeps it (run where no .venv exists:
    calling the tool would fail)."""
    final = _checkpoint(tmp_path / "run", b"weights")
    res = subprocess.run(["bash", "-c", f'source "{LIB}"; recipe_card_once "$1" --steps 9', "once", str(final)],
                         capture_output=True, text=True, timeout=60, cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert (final / "endowam_recipe.json").read_text() == '{"steps": 6}'
    (final / "endowam_recipe.json").unlink()  # without one it calls the tool (which is not there here)
    res = subprocess.run(["bash", "-c", f'source "{LIB}"; recipe_card_once "$1" --steps 9', "once", str(final)],
                         capture_output=True, text=True, timeout=60, cwd=tmp_path)  # fmt: skip
    assert res.returncode != 0 and ".venv/bin/python" in res.stderr


def _dagger(**env: str) -> subprocess.CompletedProcess:
    script = LIB.parent / "dagger_endowam.sh"
    return subprocess.run([str(script)], env={**os.environ, **env}, capture_output=True, text=True, timeout=300)


def test_dagger_script_refuses_a_later_iterations_bad_base_or_seed_before_any_work():
    """A later iteration names the previous aggregate (DAGGER_BASE) and new seeds: a base that is no
    finished dataset, a seed that is no whole number, a procedure that is none of the three, or an unknown way to pick the checkpoint, stops the script before it builds anything."""
    repo = LIB.parents[1]
    work = "outputs/test_dagger_refused"
    assert not (repo / work).exists()
    res = _dagger(DAGGER_BASE="outputs/no_such_aggregate", DAGGER_DIR=work)
    assert res.returncode == 2 and "DAGGER_BASE=outputs/no_such_aggregate is no finished LeRobotDataset" in res.stderr
    res = _dagger(DAGGER_SEED="3oo", DAGGER_DIR=work)
    assert res.returncode == 2 and "DAGGER_SEED must be a non-negative integer, got '3oo'" in res.stderr
    res = _dagger(DAGGER_TASKS="ureteroscopy colonoscopy", DAGGER_DIR=work)
    assert res.returncode == 2 and "DAGGER_TASKS must name procedures" in res.stderr and "'colonoscopy'" in res.stderr
    res = _dagger(DAGGER_PICK="best", DAGGER_DIR=work)
    assert res.returncode == 2 and "DAGGER_PICK must be last or dev_best, got 'best'" in res.stderr
    res = _dagger(DAGGER_CURVE_OUT="results/curve.v2", DAGGER_DIR=work)
    assert res.returncode == 2 and "DAGGER_CURVE_OUT names <out> of <out>.json" in res.stderr
    res = _dagger(DAGGER_SEED="0300", DAGGER_DIR=work)
    assert res.returncode == 2 and "DAGGER_SEED must be written without leading zeros" in res.stderr
    res = _dagger(DAGGER_TASKS=" ", DAGGER_DIR=work)
    assert res.returncode == 2 and "DAGGER_TASKS is empty" in res.stderr
    res = _dagger(DAGGER_BASE="/elsewhere/aggregate", DAGGER_DIR=work)
    assert res.returncode == 2 and "DAGGER_BASE and DAGGER_CURVE_OUT must be relative to the checkout" in res.stderr
    assert not (repo / work).exists()


MAP_REFUSALS = [  # (settings, what the error says)
    ({"MAP_DAGGER_STEPS": "2400 2400"}, "MAP_DAGGER_STEPS must be three step counts"),
    ({"MAP_DAGGER_STEPS": "2400 2400 2"}, "each of MAP_DAGGER_STEPS must be >= 4 (a checkpoint every steps/4), got 2"),
    ({"MAP_TEACHER_STEPS": "2k"}, "MAP_TEACHER_STEPS must be a non-negative integer, got '2k'"),
    ({"MAP_TEACHER_STEPS": "0800"}, "without leading zeros, got '0800'"),
    ({"MAP_LABEL": "map-recipe"}, "MAP_LABEL must be letters, digits or _"),
    ({"MAP_SHIP": "/elsewhere/ship"}, "MAP_SHIP and MAP_CURVE_OUT must be relative"),
    ({"MAP_CURVE_OUT": "outputs/curve.json"}, "MAP_CURVE_OUT names <out> of <out>.json and <out>.png"),
    ({"MAP_DAGGER_EPISODES": "101"}, "MAP_DAGGER_EPISODES in 1..100"),
    ({"RECIPE_BATCH": "32"}, "RECIPE_BATCH must be 16 here"),
    ({"RECIPE_STEPS": "5"}, "RECIPE_STEPS >= 6"),
]


def test_map_recipe_script_refuses_bad_settings_before_any_work():
    """scripts/train_endowam_map.sh (the shipped map + DAgger checkpoint's whole recipe) checks its
    settings before it builds or trains anything."""
    repo = LIB.parents[1]
    work = "outputs/test_map_refused"
    assert not (repo / work).exists()
    for settings, message in MAP_REFUSALS:
        env = {**os.environ, "RECIPE_DIR": work, "RECIPE_FAST": "off", **settings}
        res = subprocess.run([str(LIB.parent / "train_endowam_map.sh")], env=env, capture_output=True, text=True,
                             timeout=300)  # fmt: skip
        assert res.returncode == 2 and message in res.stderr, (settings, res.stderr)
    assert not (repo / work).exists()


def test_amp_emulated_says_whether_a_checkpoint_would_run_emulated_bfloat16(tmp_path):
    """recipe_lib's `amp_emulated CKPT` (what makes dagger_endowam.sh drive and fine-tune a bfloat16
    checkpoint in float32): true only for a config with use_amp on a CPU without bfloat16 arithmetic."""
    from lerobot_endowam.policies.endowam.modeling_endowam import cpu_has_bfloat16

    def amp(path: Path) -> subprocess.CompletedProcess:
        return subprocess.run(["bash", "-c", f'source "{LIB}"; amp_emulated "$1"', "amp", str(path)],
                              capture_output=True, text=True, timeout=120, cwd=LIB.parents[1])

    def emulated(path: Path) -> bool:
        res = amp(path)
        assert res.returncode == 0 and res.stdout.strip() in ("yes", "no"), res.stderr[-2000:]
        return res.stdout.strip() == "yes"

    for use_amp in (True, False):
        ckpt = tmp_path / f"amp_{use_amp}"
        ckpt.mkdir()
        (ckpt / "config.json").write_text(f'{{"type": "endowam", "use_amp": {str(use_amp).lower()}}}')
        assert emulated(ckpt) == (use_amp and not cpu_has_bfloat16())
    probe = tmp_path / "probe.pt"
    probe.write_bytes(b"a pixel probe: one file, no config")
    assert not emulated(probe)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text("{not json")
    res = amp(broken)  # an unreadable config stops the script, it is not read as "no"
    assert res.returncode != 0 and "could not read" in res.stderr
