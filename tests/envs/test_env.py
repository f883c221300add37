"""The endoscope env: gymnasium API, determinism, outcomes, protocol, bad input."""

import math

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from lerobot_env_endoscope import protocol
from lerobot_env_endoscope.env import EndoscopeEnv
from lerobot_env_endoscope.expert import run_episode
from lerobot_env_endoscope.procedures import PROCEDURES, SHIFTS, SPECS
from lerobot_env_endoscope.scene import SEG_BRANCH, SEG_TARGET

TASKS = list(PROCEDURES)


@pytest.mark.parametrize("task", TASKS)
def test_gymnasium_env_checker(task):
    env = EndoscopeEnv(task, max_episode_steps=20)
    check_env(env, skip_render_check=False)
    env.close()


def _rollout(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    frames, infos = [obs["pixels"]], []
    for a in actions:
        obs, _, term, trunc, info = env.step(a)
        frames.append(obs["pixels"])
        infos.append(info)
        if term or trunc:
            break
    return np.stack(frames), infos


def test_same_seed_same_frames_and_outcome_different_seed_different_lumen():
    env = EndoscopeEnv("ureteroscopy", max_episode_steps=25)
    actions = [np.array([0.6, 0.3, -0.2], np.float32)] * 25
    f1, i1 = _rollout(env, 7, actions)
    f2, i2 = _rollout(env, 7, actions)
    assert np.array_equal(f1, f2)
    assert [i["outcome"] for i in i1] == [i["outcome"] for i in i2]
    env.reset(seed=7)
    pts7 = env.lumen.main.points.copy()
    env.reset(seed=8)
    assert pts7.shape != env.lumen.main.points.shape or not np.allclose(pts7, env.lumen.main.points)
    f3, _ = _rollout(env, 8, actions[:1])
    assert not np.array_equal(f1[0], f3[0])


def test_frames_are_circular_fov_uint8():
    env = EndoscopeEnv("esophagoscopy", image_size=96)
    obs, _ = env.reset(seed=0)
    img = obs["pixels"]
    assert img.shape == (96, 96, 3) and img.dtype == np.uint8
    assert img[0, 0].max() == 0 and img[-1, -1].max() == 0  # outside the circle: black
    assert img[48, 48].max() > 0 or img[40:56, 30:66].max() > 0
    assert np.array_equal(env.render(), img)


@pytest.mark.parametrize("task", TASKS)
def test_each_outcome_reached_by_a_scripted_sequence(task):
    env = EndoscopeEnv(task, max_episode_steps=40)
    # Pushing in with full bending drives the tip into the entrance funnel.
    _, infos = _rollout(env, 1, [np.array([1.0, 0.0, 1.0])] * 40)
    assert infos[-1]["outcome"] == "wall_impaction" and not infos[-1]["is_success"]
    # Holding still in view of the lumen runs out the clock.
    _, infos = _rollout(env, 1, [np.zeros(3)] * 40)
    assert infos[-1]["outcome"] == "timeout" and len(infos) == 40
    assert all(i["outcome"] == "running" for i in infos[:-1])
    # Bending away from the lumen without advancing loses it (ureteroscopy's wide bladder).
    if task == "ureteroscopy":
        _, infos = _rollout(env, 1, [np.array([0.0, 0.0, 1.0])] * 40)
        assert infos[-1]["outcome"] == "lumen_loss"


def test_lumen_loss_in_every_procedure_seed_exists():
    # With the view bent away from the lumen, some seed of each procedure loses it.
    for task in TASKS:
        env = EndoscopeEnv(task, max_episode_steps=40)
        outcomes = {_rollout(env, s, [np.array([0.0, 0.0, 1.0])] * 40)[1][-1]["outcome"] for s in range(4)}
        assert "lumen_loss" in outcomes, (task, outcomes)


@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds(task):
    env = EndoscopeEnv(task)
    results = [run_episode(env, seed) for seed in range(1000, 1004)]
    wins = [r for r in results if r["outcome"] == "success"]
    assert len(wins) == len(results), results
    assert all(r["is_success"] for r in wins)


@pytest.mark.parametrize("task,seed", [("ureteroscopy", 3001), ("ercp", 3003)])
def test_the_reference_expert_detours_when_a_tortuous_lumen_stalls_it(task, seed):
    """Under the geometry shift these two lumens stall the expert: in the ureter every safe command is
    a no-op; in the duodenum it retracts from the wall and comes back to the same spot. Without
    detours (the recording's expert) it times out there, far from the target; the reference
    (`run_episode`) backs off, detours and reaches the target."""
    from lerobot_env_endoscope.expert import Expert

    env = EndoscopeEnv(task, shift="geometry")
    assert run_episode(env, seed)["outcome"] == "success"
    env.reset(seed=seed)
    expert, done, steps = Expert(env), False, 0
    while not done:
        _, _, term, trunc, info = env.step(expert.act())
        done, steps = term or trunc, steps + 1
    assert info["outcome"] == "timeout" and env.path_position() < env.lumen.target_path_s - 10.0, (
        steps,
        info,
    )


def test_success_only_when_hold_met_then_terminates():
    env = EndoscopeEnv("ercp")
    obs, info = env.reset(seed=1000)
    from lerobot_env_endoscope.expert import Expert

    ex, flags = Expert(env), []
    while True:
        obs, r, term, trunc, info = env.step(ex.act())
        flags.append(info["is_success"])
        if term or trunc:
            break
    assert info["outcome"] == "success" and term and r == 1.0
    assert flags[-1] and not any(flags[:-1])  # success is reported once, on the final step
    with pytest.raises(RuntimeError, match="already ended"):
        env.step(np.zeros(3))


def test_viewpoint_protocol_offsets():
    rolls = [protocol.roll_offset_deg(s) for s in range(320, 352)]
    assert len(set(np.round(rolls, 6))) == 32
    gaps = np.diff(np.sort(rolls))
    assert np.allclose(gaps, 360 / 32)
    assert min(protocol.distance_to_training_angles(r) for r in rolls) >= 5.0
    env = EndoscopeEnv("ercp")
    _, info = env.reset(seed=5)
    assert info["roll_offset_deg"] == pytest.approx(protocol.roll_offset_deg(5))
    # The roll offset really rotates the camera: same lumen, different roll -> rotated frame.
    a = EndoscopeEnv("ercp", roll_offset_deg=0.0).reset(seed=5)[0]["pixels"]
    b = EndoscopeEnv("ercp", roll_offset_deg=90.0).reset(seed=5)[0]["pixels"]
    assert not np.array_equal(a, b)


def test_bad_actions_fail_clearly_and_out_of_range_is_clipped():
    env = EndoscopeEnv("ercp")
    env.reset(seed=3)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0, 0]))
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        env.step(np.zeros(4))
    e1, e2 = EndoscopeEnv("ercp"), EndoscopeEnv("ercp")
    e1.reset(seed=3)
    e2.reset(seed=3)
    o1 = e1.step(np.array([5.0, -3.0, 2.0]))[0]
    o2 = e2.step(np.array([1.0, -1.0, 1.0]))[0]
    assert np.array_equal(o1["pixels"], o2["pixels"]) and np.array_equal(o1["agent_pos"], o2["agent_pos"])


def test_unknown_task_or_shift_lists_choices():
    with pytest.raises(ValueError, match="ureteroscopy, esophagoscopy, ercp"):
        EndoscopeEnv("colonoscopy")
    with pytest.raises(ValueError, match="reflectance"):
        EndoscopeEnv("ercp", shift="lighting")


@pytest.mark.parametrize("shift", SHIFTS)
def test_shifts_change_the_scene(shift):
    base = EndoscopeEnv("ureteroscopy").reset(seed=11)[0]["pixels"]
    env = EndoscopeEnv("ureteroscopy", shift=shift)
    shifted = env.reset(seed=11)[0]["pixels"]
    if shift.startswith("target"):  # the target is not in view at the start: check the scene
        lm = env.lumen.target
        ref = EndoscopeEnv("ureteroscopy")
        ref.reset(seed=11)
        gid_shift = env.scene.model.geom(f"lm{env.lumen.landmarks.index(lm)}")
        gid_ref = ref.scene.model.geom(f"lm{ref.lumen.landmarks.index(ref.lumen.target)}")
        assert (
            not np.allclose(gid_shift.size, gid_ref.size)
            or not np.allclose(gid_shift.rgba, gid_ref.rgba)
            or gid_shift.type != gid_ref.type
        )
    else:
        assert not np.array_equal(base, shifted)


def test_wall_moves_and_contact_matches_the_drawn_wall():
    env = EndoscopeEnv("esophagoscopy")
    env.reset(seed=2)
    scene = env.scene
    v0 = scene.mesh.vertices(env.deform, 0.0)
    v1 = scene.mesh.vertices(env.deform, 1.3)
    assert np.abs(v1 - v0).max() > 0.3  # peristalsis / breathing move the wall by > 0.3 mm
    # Points on the drawn wall are at zero clearance in the contact model (same deformation).
    scene.set_time(1.2)
    env.wall_centres, env.wall_radii = scene.wall_state()
    verts = scene.mesh.vertices(env.deform, 1.2)
    sel = verts[:: max(1, len(verts) // 200)]
    sel_s = scene.mesh.path_s[:: max(1, len(verts) // 200)]
    inner = sel_s > env.lumen.entrance_s + 10
    clear = env.clearance(sel[inner])
    assert np.median(np.abs(clear)) < 0.3


def test_annotations_segment_the_target():
    env = EndoscopeEnv("ercp")
    env.reset(seed=1000)
    from lerobot_env_endoscope.expert import Expert

    ex = Expert(env)
    seen = False
    for _ in range(300):
        _, _, term, trunc, info = env.step(ex.act())
        if env.task_region()["phase"] == "localization" and env.task_region()["visible"]:
            seg, depth = env.scene.render_annotations()
            seen = (seg == SEG_TARGET).sum() > 0
            assert depth.shape == seg.shape and np.isfinite(depth).all()
            if seen:
                break
        if term or trunc:
            break
    assert seen


def test_calyces_leave_the_renal_pelvis():
    """The calyces branch off where the main lumen has widened into the pelvis, not off the ureter
    (the radius knots are in the centreline parameter, the branch position in arc length)."""
    env = EndoscopeEnv("ureteroscopy")
    for seed in range(1000, 1012):
        env.reset(seed=seed)
        main = env.lumen.main
        pelvis = main.radius.max()
        for name in ("upper", "middle", "lower"):
            assert main.radius_at(env.lumen.tubes[name].parent_s) > 0.8 * pelvis, (seed, name)


def test_outcome_log_names_the_tubes_the_tip_was_in(tmp_path):
    """The outcome log's `tubes` is the order of tubes the tip was in: the expert enters the
    instructed calyx (each calyx once), and steered along the middle calyx's path in a lumen whose
    instruction names the lower one, the log shows the wrong branch it entered."""
    import json

    from lerobot_env_endoscope.anatomy import _join_path
    from lerobot_env_endoscope.expert import Expert
    from lerobot_env_endoscope.wrappers import OutcomeLog

    log = tmp_path / "outcomes.jsonl"

    def drive(seed, branch=None):
        env = OutcomeLog(EndoscopeEnv("ureteroscopy", image_size=32, max_episode_steps=400), str(log))
        env.reset(seed=seed)
        lumen = env.unwrapped.lumen
        if branch is not None:  # the path (the expert's lookahead) leads into another calyx
            lumen.path = _join_path(lumen.main, lumen.tubes[branch])
            lumen.target_path_s = float(lumen.path.s[-1])
        expert, done = Expert(env, detours=True), False
        while not done:
            _, _, term, trunc, _ = env.step(expert.act())
            done = term or trunc
        env.close()

    for seed in (3000, 3003, 3005):  # lower, upper, middle
        drive(seed)
    drive(3000, branch="middle")
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["target"] for r in records] == ["lower", "upper", "middle", "lower"]
    for r in records[:3]:
        assert r["outcome"] == "success" and r["tubes"] == ["main", r["target"]], r
    assert records[3]["outcome"] != "success" and records[3]["tubes"] == ["main", "middle"], records[3]


def test_the_tip_is_in_a_calyx_only_past_the_main_lumens_wall():
    """A calyx's centreline starts inside the pelvis (0.55 radii off its axis): a tip there is still in
    the main lumen; deep in the calyx it is in the calyx."""
    env = EndoscopeEnv("ureteroscopy", image_size=32)
    env.reset(seed=3000)

    def tube_at(p):
        env._centre_dist = np.linalg.norm(env.wall_centres - p, axis=1)
        env._cache = {}
        return env.tip_tube()

    for name in ("upper", "middle", "lower"):
        calyx = env.lumen.tubes[name]
        assert tube_at(calyx.points[0]) == "main", name
        assert tube_at(calyx.points[len(calyx.points) // 2]) == name, name
    assert tube_at(env.lumen.main.points[len(env.lumen.main.points) // 3]) == "main"


def test_counterfactual_instruction_names_another_calyx_and_the_log_keeps_both(tmp_path):
    """instruction_target changes only the instruction: the same seed draws the same lumen (target,
    frames), the task string names the other calyx, and the outcome log keeps the drawn target
    beside the one the instruction named."""
    import json

    from lerobot_env_endoscope.wrappers import OutcomeLog

    own, told = (
        EndoscopeEnv("ureteroscopy", image_size=32),
        EndoscopeEnv("ureteroscopy", image_size=32, instruction_target="upper"),
    )
    obs_own, _ = own.reset(seed=3000)  # the lower calyx's seed
    obs_told, _ = told.reset(seed=3000)
    assert own.lumen.target_choice == told.lumen.target_choice == "lower"
    assert np.array_equal(obs_own["pixels"], obs_told["pixels"])
    assert "lower calyx" in own.task_description and "upper calyx" in told.task_description
    assert own.task_description.replace("lower", "upper") == told.task_description
    log = tmp_path / "outcomes.jsonl"
    env = OutcomeLog(
        EndoscopeEnv("ureteroscopy", image_size=32, max_episode_steps=2, instruction_target="upper"), str(log)
    )
    env.reset(seed=3000)
    env.step(np.zeros(3, np.float32))
    env.step(np.zeros(3, np.float32))
    record = json.loads(log.read_text())
    assert record["target"] == "lower" and record["instruction_target"] == "upper"
    with pytest.raises(ValueError, match=r"instruction_target 'major' is not a target of ureteroscopy"):
        EndoscopeEnv("ureteroscopy", instruction_target="major")


def test_contact_balls_stay_inside_the_drawn_domes():
    """On a domed end the contact model's union of balls is the drawn hemisphere: no point the tip
    may reach lies beyond the cap (where it would see the wall from behind)."""
    env = EndoscopeEnv("ureteroscopy")
    env.reset(seed=1003)
    for tube in env.lumen.tubes.values():
        end_r = float(tube.radius[-60:].max())  # the cap's radius: the end's (pelvis, calyx) widest
        centre = tube.point_at(tube.s[-1] - end_r)
        rng = np.random.default_rng(0)
        pts = centre + rng.uniform(-1.6 * end_r, 1.6 * end_r, (4000, 3))
        inside = env.lumen.wall_clearance(pts, tube.points, tube.balls) > 0  # this tube's balls only
        beyond = (pts - centre) @ tube.tangent[-1] > 0  # in the cap's half-space
        far = np.linalg.norm(pts - centre, axis=1) > end_r + 0.05
        assert inside.sum() > 500 and not (inside & beyond & far).any(), tube.name
        # The drawn rings are the hemisphere itself (its radius sqrt(R^2 - x^2), x into the cap).
        x = tube.s - (tube.s[-1] - end_r)
        cap = x > 0
        np.testing.assert_allclose(
            tube.radius[cap], np.sqrt(np.clip(end_r**2 - x[cap] ** 2, 0, None)), rtol=0.01, atol=0.02
        )


@pytest.mark.parametrize("task", TASKS)
def test_the_wall_is_closed_along_expert_runs(task):
    """Nothing inside the field of view sees past the wall (the far plane): the mouths of the
    branches are joined to the main wall and the domes hold the tip. Before, up to 35 % of a frame
    did near a calyx. What remains are hairline cracks of a few pixels along chunk seams (MuJoCo
    stores each chunk's float32 vertices about its own centre, so a shared ring differs in the last
    bits), hence a bound of 0.2 % of the view rather than zero."""
    from lerobot_env_endoscope.expert import Expert

    env = EndoscopeEnv(task)
    n = env.image_size
    yy, xx = np.mgrid[0:n, 0:n]
    fov = np.hypot(xx - (n - 1) / 2, yy - (n - 1) / 2) <= 0.95 * n / 2
    far_plane = 0.9 * 2.0 * 200.0  # Scene: zfar 2 x extent 200 mm
    for seed in (1003, 1013):  # ureteroscopy: into the calyx and up to the pelvis' end
        env.reset(seed=seed)
        ex = Expert(env)
        worst, branch_seen = 0.0, False
        while True:
            seg, depth = env.scene.render_annotations()
            worst = max(worst, float((depth[fov] > far_plane).mean()))
            branch_seen |= bool((seg == SEG_BRANCH).any())
            _, _, term, trunc, info = env.step(ex.act())
            if term or trunc:
                break
        assert info["outcome"] == "success" and worst < 0.002, (seed, worst)
        # Only the instructed calyx's wall is the branch class (the instruction names it).
        assert branch_seen == env.spec_.target_in_branch, seed
        scene = env.scene
        tubes = {
            span[0]
            for g, span in zip(scene._chunk_geoms, scene.mesh.chunk_span, strict=True)
            if g in scene._branch_geoms
        }
        assert tubes == ({env.lumen.target.tube} if env.spec_.target_in_branch else set()), seed
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_partial_wall_upload_draws_the_full_deformed_wall(task):
    """Only the wall chunks in view are re-shaped, uploaded and drawn; the frame must equal
    re-uploading and drawing every chunk at the same wall time (the deformation stays visible)."""
    from lerobot_env_endoscope.expert import Expert

    env = EndoscopeEnv(task)
    env.reset(seed=1001)
    scene = env.scene
    assert len(scene.mesh.chunks) > 4

    # The chunks' triangles are exactly the wall's, on the same (shared) vertices: no seam.
    def rows(f):
        f = np.sort(f, 1)
        return f[np.lexsort(f.T[::-1])]

    assert np.array_equal(
        rows(np.concatenate([idx[f] for idx, f in scene.mesh.chunks])), rows(scene.mesh.faces)
    )
    assert len(np.intersect1d(scene.mesh.chunks[0][0], scene.mesh.chunks[1][0])) >= 18  # a shared ring
    ex = Expert(env)
    compared, culled, stale = 0, 0, 0
    for i in range(120):
        _, _, term, trunc, _ = env.step(ex.act())
        if term or trunc:
            break
        if i % 7 == 3:
            part = scene.render()
            culled += int((~scene._shown).sum())
            stale += int(((scene._chunk_t != scene.wall_t) & ~scene._chunk_still).sum())
            scene.partial_upload = False
            full = scene.render()
            scene.partial_upload = True
            assert np.array_equal(part, full), f"step {i}: partial upload differs from the full one"
            compared += 1
    assert compared >= 5 and culled > 0 and stale > 0  # chunks were left out and some were out of date
    # The wall really moves between two wall times (the drawn deformation is visible).
    scene.set_time(scene.wall_t + 0.7)
    assert not np.array_equal(scene.render(), full)
    env.close()


class _Recorder:
    """Records the tip clearance and every line-of-sight decision of a step (no behaviour change)."""

    def reset(self, **kw):
        self.clear_log, self.los_log = [], []
        return super().reset(**kw)

    def _judge(self):
        self.clear_log.append(self.tip_clearance())
        return super()._judge()

    def line_of_sight(self, p, stop_short=1.0):
        out = super().line_of_sight(p, stop_short)
        self.los_log.append((self.steps, *np.round(p, 6), out))
        return out


class _FastEnv(_Recorder, EndoscopeEnv):
    pass


class _ReferenceEnv(_Recorder, EndoscopeEnv):
    """The straightforward geometry: every clearance a brute-force max over all wall samples with
    np.linalg.norm, the line of sight as np.linspace points through it, nothing memoised."""

    def clearance(self, points):
        pts = np.atleast_2d(points)
        dist = np.linalg.norm(pts[:, None, :] - self.wall_centres[None, :, :], axis=2)
        return (self.wall_radii[None, :] - dist).max(axis=1)

    def tip_clearance(self):
        return float(self.clearance(self.tip_pos)[0])

    def line_of_sight(self, p, stop_short=1.0):
        d = np.asarray(p) - self.tip_pos
        dist = float(np.linalg.norm(d))
        if dist <= stop_short:
            out = True
        else:
            w = np.linspace(0.05, 1.0 - stop_short / dist, 8)
            out = bool(np.all(self.clearance(self.tip_pos + w[:, None] * d) > -0.3))
        self.los_log.append((self.steps, *np.round(p, 6), out))
        return out

    def project(self, p, radius):
        key = ("project", *np.round(p, 6), radius)
        if key not in self._cache:
            c = self.to_camera(p)
            if c[2] <= 0.5:
                self._cache[key] = 0.0, 0.0, 0.0, False
            else:
                dx, dy = c[0] / c[2] / self._tan, c[1] / c[2] / self._tan
                rad = radius / c[2] / self._tan
                self._cache[key] = (
                    float(dx),
                    float(dy),
                    float(rad),
                    math.hypot(dx, dy) < 1.0 and self.line_of_sight(p),
                )
        return self._cache[key]

    def _judge(self):  # every query made, in the order the rules read
        rules = self.rules
        self.clear_log.append(self.tip_clearance())
        clear = float(self.clearance(self.tip_pos)[0])
        if self.spec_.scope_radius - clear > rules.impaction_margin:
            self.outcome = "wall_impaction"
            return True
        tgt = self.target_position()
        tdx, tdy, _, t_vis = self.project(tgt, float(self.lumen.target.size.max()))
        region = self.task_region()
        lumen_vis = region["visible"] or self.project(*self.lookahead_point())[3]
        self._lost = 0 if (lumen_vis or t_vis) else self._lost + 1
        if self._lost >= rules.lost_steps:
            self.outcome = "lumen_loss"
            return True
        dist = float(np.linalg.norm(tgt - self.tip_pos)) - float(self.lumen.target.size.max())
        reached = t_vis and dist < rules.reach_distance and math.hypot(tdx, tdy) < rules.centred_radius
        self._held = self._held + 1 if reached else 0
        if self._held >= rules.hold_steps:
            self.outcome = "success"
            return True
        return False

    def lookahead_point(self, s_tip=None):
        path = self.lumen.path
        s_tip = self.path_position() if s_tip is None else s_tip
        r = path.radius_at(s_tip)
        s_look = min(s_tip + float(np.clip(3.0 * r, 8.0, 24.0)), path.s[-1] - path.radius[-1])
        return path.point_at(s_look) + self.deform.offset(np.array([s_look]), self.scene.wall_t)[
            0
        ], path.radius_at(s_look)

    def target_position(self):
        k = next(i for i, lm in enumerate(self.lumen.landmarks) if lm.is_target)
        return self.scene.landmark_position(k)


def _twin_rollout(fast, ref, seed, policy):
    """Step both envs with the same policy; assert identical frames, states, rewards and infos."""
    from lerobot_env_endoscope.expert import Expert

    o1, i1 = fast.reset(seed=seed)
    o2, i2 = ref.reset(seed=seed)
    assert np.array_equal(o1["pixels"], o2["pixels"]) and i1 == i2
    experts = (Expert(fast), Expert(ref)) if policy == "expert" else None
    for k in range(fast.max_episode_steps):
        if experts:
            a1, a2 = experts[0].act(), experts[1].act()
            assert np.array_equal(a1, a2), (seed, k)
        else:
            a1 = a2 = policy[k % len(policy)]
        r1, r2 = fast.step(a1), ref.step(a2)
        assert np.array_equal(r1[0]["pixels"], r2[0]["pixels"]) and np.array_equal(
            r1[0]["agent_pos"], r2[0]["agent_pos"]
        )
        assert r1[1:] == r2[1:], (seed, k, r1[1:], r2[1:])
        if r1[2] or r1[3]:
            break
    # The fast env skips the target's line of sight where it cannot decide anything: its
    # decisions are a subset of the reference's, each the same.
    assert set(fast.los_log) <= set(ref.los_log) and len(fast.clear_log) == len(ref.clear_log)
    np.testing.assert_allclose(fast.clear_log, ref.clear_log, rtol=0, atol=1e-9)
    return r1[4]["outcome"], fast.steps


# Ureteroscopy (its calyces, the most branches) in every run; the two others with --all (12 s each).
@pytest.mark.parametrize(
    "task", [t if t == "ureteroscopy" else pytest.param(t, marks=pytest.mark.slow) for t in TASKS]
)
def test_fast_geometry_matches_the_brute_force_reference(task):
    """The vectorised clearance / line of sight and the per-step memos change nothing: the expert
    and fixed command sequences give the same frames, outcomes and step counts as brute force."""
    fast, ref = _FastEnv(task, max_episode_steps=400), _ReferenceEnv(task, max_episode_steps=400)
    outcomes = {}
    for seed in (1000, 1001, 1002):
        outcomes[("expert", seed)] = _twin_rollout(fast, ref, seed, "expert")
    fixed = {
        "push_bend": [np.array([1.0, 0.0, 1.0])],
        "still": [np.zeros(3)],
        "bend_away": [np.array([0.0, 0.0, 1.0])],
        "wiggle": [np.array([0.5, 0.8, -0.6]), np.array([0.3, -0.4, 0.7]), np.array([-0.2, 0.1, 0.0])],
    }
    for name, seq in fixed.items():
        for seed in (1, 2):
            fast.max_episode_steps = ref.max_episode_steps = 40 if name != "wiggle" else 120
            outcomes[(name, seed)] = _twin_rollout(fast, ref, seed, seq)
    expected = {"success", "wall_impaction", "timeout"} | (
        {"lumen_loss"} if task == "ureteroscopy" else set()
    )
    assert {o for o, _ in outcomes.values()} >= expected, outcomes


def test_line_of_sight_and_clearance_match_brute_force(monkeypatch):
    from lerobot_env_endoscope import anatomy

    fast, ref = EndoscopeEnv("ureteroscopy"), _ReferenceEnv("ureteroscopy")
    rng = np.random.default_rng(0)
    for seed in (3, 4):
        fast.reset(seed=seed)
        ref.reset(seed=seed)
        for _ in range(30):
            fast.step(np.array([0.6, 0.3, 0.1]))
            ref.step(np.array([0.6, 0.3, 0.1]))
            if fast.outcome != "running":
                break
            # Points around the tip (some through the wall, some short of stop_short).
            pts = fast.tip_pos + rng.normal(scale=8.0, size=(60, 3))
            for p in pts:
                assert fast.line_of_sight(p) == ref.line_of_sight(p)
                fast._cache.clear()
                ref._cache.clear()
                assert fast.project(p, 1.0) == ref.project(p, 1.0)
            np.testing.assert_allclose(fast.clearance(pts), ref.clearance(pts), atol=1e-9)
            np.testing.assert_allclose(fast.clearance(pts[0]), ref.clearance(pts[0]), atol=1e-9)
            assert fast.tip_clearance() == float(fast.clearance(fast.tip_pos)[0])
            assert abs(fast.tip_clearance() - ref.tip_clearance()) < 1e-9
    # Large queries are evaluated in blocks of rows: same values.
    monkeypatch.setattr(anatomy, "_CLEARANCE_BLOCK", 1000)
    np.testing.assert_allclose(fast.clearance(pts), ref.clearance(pts), atol=1e-9)
    # The undeformed default and an empty sample set.
    c, r = fast.lumen.samples()
    brute = (r[None] - np.linalg.norm(pts[:, None] - c[None], axis=2)).max(1)
    np.testing.assert_allclose(fast.lumen.wall_clearance(pts), brute, atol=1e-9)
    assert np.all(fast.lumen.wall_clearance(pts, c[:0], r[:0]) == -np.inf)


def test_gym_make_runs_each_procedure_to_its_own_step_limit():
    """The registration adds no TimeLimit: ureteroscopy's 360 steps are not cut at another number."""
    import gymnasium

    import lerobot_env_endoscope  # noqa: F401  (registers the id)

    env = gymnasium.make("lerobot_env_endoscope/Endoscope-v0", task="ureteroscopy", image_size=32)
    try:
        assert env.spec.max_episode_steps is None
        env.reset(seed=3)
        hold = np.zeros(3, np.float32)  # standing still: only the step limit can end the episode
        step, term, trunc = 0, False, False
        while not (term or trunc) and step < 1000:
            _, _, term, trunc, info = env.step(hold)
            step += 1
        assert (step, term, trunc, info["outcome"]) == (
            SPECS["ureteroscopy"].max_steps,
            False,
            True,
            "timeout",
        )
        assert SPECS["ureteroscopy"].max_steps == 360
    finally:
        env.close()


@pytest.mark.parametrize("bad", [0, -5, 2.5])
def test_max_episode_steps_must_be_a_positive_int(bad):
    with pytest.raises(ValueError, match=r"max_episode_steps must be an int >= 1"):
        EndoscopeEnv("ercp", image_size=32, max_episode_steps=bad)
