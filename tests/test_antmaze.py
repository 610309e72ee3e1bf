"""AntMaze in MJX (``qgdp_jax.envs.antmaze``, ``qgdp_jax.data.antmaze_data``): geometry, task
semantics, BFS waypoints, MJX against C MuJoCo, and the dataset protocol at a reduced size.

The MJX parts compile an RK4 ant in a maze (minutes on a 2-core CPU), so they run once, in two
subprocesses started together (``_worker`` below): "physics" (float64; one compile of reset and
step: a rollout beside C MuJoCo on the same XML, the 29-d observation, goal reward and
termination, the time limit) and "dataset" (float32; a 2-episode build through
``qgdp_jax.data.generated``). Everything else is numpy / C MuJoCo.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qgdp_jax.envs import antmaze
from qgdp_jax.data import antmaze_data

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAST_XLA = "--xla_backend_optimization_level=1 --xla_llvm_disable_expensive_passes=true"
PHYS_STEPS = 6
PHYS_EPISODE = 3
QPOS_TOL = 2e-3       # |qpos_mjx - qpos_c| over PHYS_STEPS steps, float64, ant against a wall
# (MJX's capsule-box collider is not C's: the rollout differs from the first step, where a
# foot hits the wall, by far less than the wall changes it)


# ------------------------------------------------------------------------------ geometry

@pytest.mark.parametrize("maze", list(antmaze.MAZES))
def test_walls_exactly_where_the_map_says(maze):
    import mujoco
    m = antmaze.mj_model(maze)
    rows = antmaze.MAZES[maze]
    boxes = {}
    for g in range(m.ngeom):
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
            boxes[mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)] = g
    want = {f"block_{i}_{j}" for i, r in enumerate(rows) for j, ch in enumerate(r) if ch == "1"}
    assert set(boxes) == want
    assert antmaze.wall_geom_ids(m) == set(boxes.values())      # the walls, and only they
    assert antmaze.wall_geom_ids(antmaze.mj_model(None)) == set()   # the bare ant: none
    for name, g in boxes.items():
        i, j = map(int, name.split("_")[1:])
        np.testing.assert_allclose(m.geom_pos[g], [4 * j - 4, 4 * i - 4, 1.0])
        np.testing.assert_allclose(m.geom_size[g], [2.0, 2.0, 1.0])
        assert m.geom_contype[g] == 1 and m.geom_conaffinity[g] == 1
    # every free cell's centre is outside all boxes, every wall cell's inside one
    lo = m.geom_pos[list(boxes.values()), :2] - 2.0
    hi = m.geom_pos[list(boxes.values()), :2] + 2.0
    for i, r in enumerate(rows):
        for j, ch in enumerate(r):
            p = np.array([4 * j - 4, 4 * i - 4], float)
            inside = np.any(np.all((lo < p) & (p < hi), axis=1))
            assert inside == (ch == "1"), (i, j)


def test_start_goal_cells_and_eval_goals():
    for maze in antmaze.MAZES:
        assert antmaze.start_cell(maze) == (1, 1)
        np.testing.assert_allclose(antmaze.cell_xy(maze, 1, 1), [0, 0])
        m = antmaze.mj_model(maze)
        np.testing.assert_allclose(m.qpos0[:3], [0, 0, 0.75])   # the ant starts at R
    assert antmaze.goal_cells("umaze") == [(3, 1)]
    assert antmaze.goal_cells("medium") == [(2, 6), (5, 1), (6, 5)]
    assert len(antmaze.goal_cells("large")) == 7
    centres = {"antmaze-umaze": (0, 8), "antmaze-medium-play": (20, 20),
               "antmaze-large-diverse": (32, 24)}
    import jax
    for task, c in centres.items():
        t = antmaze.get_task(task)
        np.testing.assert_allclose(antmaze.cell_xy(t.maze, *t.eval_cell), c)
        keys = jax.random.split(jax.random.PRNGKey(0), 256)
        g = np.asarray(jax.vmap(lambda k: antmaze.eval_goal(task, k))(keys))
        # D4RL: max(c - 1 + U(0, 1) + U(0, 0.5), 0) per axis: mean c - 0.25 where unclamped
        lo = np.maximum(np.array(c) - 1.0, 0.0)
        assert np.all(g >= lo - 1e-6) and np.all(g <= np.array(c) + 0.5 + 1e-6)
        for ax in range(2):
            if c[ax] > 0:
                assert abs(g[:, ax].mean() - (c[ax] - 0.25)) < 0.08
            else:   # umaze's x: clamped at 0 most of the time
                assert 0.5 < np.mean(g[:, ax] == 0) < 1
    assert [antmaze.get_task(n).episode_length for n in antmaze.TASK_NAMES] == \
        [700, 700, 1000, 1000, 1000, 1000]
    assert antmaze.get_task("antmaze-medium-diverse-v2").name == "antmaze-medium-diverse"
    with pytest.raises(antmaze.AntMazeError, match="known: antmaze-umaze"):
        antmaze.get_task("antmaze-huge-play")


def test_max_geom_pairs_is_the_first_numeric_and_limits_mjx_contacts():
    from mujoco import mjx
    from mujoco.mjx._src import collision_driver
    m = antmaze.mj_model("umaze")
    assert m.nnumeric == 2 and m.numeric_adr[0] == 0 and m.numeric_data[0] == 16
    assert collision_driver._numeric(m, "max_geom_pairs") == 16
    limited = mjx.make_data(mjx.put_model(m, impl="jax"))._impl.contact.dist.shape[0]
    full = antmaze.mj_model("umaze", None)
    unlimited = mjx.make_data(mjx.put_model(full, impl="jax"))._impl.contact.dist.shape[0]
    # 12 capsules x 2 + sphere on the floor; 16 capsule-box pairs x 2 + 16 sphere-box
    assert limited == 25 + 32 + 16
    assert unlimited == 25 + 2 * 12 * 18 + 18


def test_xy_to_rowcol_is_d4rls_offset_mapping():
    xy = np.array([[0.0, 0.0], [-1.5, 0.0], [2.9, 0.0], [3.0, 0.0], [0.0, 7.2], [20.5, 19.0]])
    got = antmaze.xy_to_rowcol("medium", xy)
    # row/col = floor((max(v, 1e-4) + 4 + 1) / 4)
    np.testing.assert_array_equal(got, [[1, 1], [1, 1], [1, 1], [1, 2], [3, 1], [6, 6]])


# ------------------------------------------------------------------------------ BFS

def _distances(maze, goal):
    m = antmaze.maze_map(maze)
    dist = {goal: 0}
    q = deque([goal])
    while q:
        r, c = q.popleft()
        for n in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            if m[n] != "1" and n not in dist:
                dist[n] = dist[(r, c)] + 1
                q.append(n)
    return dist


def test_bfs_path_umaze_constructed():
    assert antmaze.bfs_path("umaze", (1, 1), (3, 1)) == [
        (1, 1), (1, 2), (1, 3), (2, 3), (3, 3), (3, 2), (3, 1)]
    assert antmaze.bfs_path("umaze", (3, 1), (1, 1)) == [
        (3, 1), (3, 2), (3, 3), (2, 3), (1, 3), (1, 2), (1, 1)]


@pytest.mark.parametrize("maze,goal,length", [("medium", (6, 6), 10), ("large", (7, 9), 14)])
def test_bfs_paths_are_shortest_and_follow_free_cells(maze, goal, length):
    m = antmaze.maze_map(maze)
    # hand-counted shortest routes from R (both equal the Manhattan distance)
    assert len(antmaze.bfs_path(maze, (1, 1), goal)) - 1 == length
    for g in antmaze.free_cells(maze):
        dist = _distances(maze, g)
        for s in antmaze.free_cells(maze):
            path = antmaze.bfs_path(maze, s, g)
            assert path[0] == s and path[-1] == g
            assert len(path) - 1 == dist[s]
            for a, b in zip(path, path[1:]):
                assert abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 and m[b] != "1"


def test_bfs_answers_for_wall_cells_next_to_the_maze():
    # D4RL's offset mapping can put the robot "in" a wall cell: aim at a free neighbour on a
    # shortest path (umaze: wall (2, 2) sits between (1, 2) and (3, 2))
    t = antmaze.next_cell_table("umaze")
    assert tuple(t[3, 1, 2, 2]) == (3, 2)
    assert tuple(t[1, 1, 2, 2]) == (1, 2)
    assert tuple(t[3, 1, 0, 0]) == (0, 0)   # no free neighbour: stay


def test_waypoint_direction():
    import jax
    import jax.numpy as jnp
    key = jax.random.PRNGKey(0)
    goal = jnp.array([0.3, 8.2])
    d = np.asarray(antmaze.waypoint_direction("umaze", jnp.array([0.0, 0.0]), goal, key))
    assert abs(np.linalg.norm(d) - 10.0) < 1e-4
    # next cell (1, 2), aimed at its centre (4, 0) - 1 + U(0, 1): x in [3, 4], y in [-1, 0]
    assert d[0] > 0 and -np.arctan2(1, 3) - 1e-6 <= np.arctan2(d[1], d[0]) <= 1e-6
    xy = jnp.array([0.2, 7.0])   # in the goal's cell: aim at the goal itself
    d = np.asarray(antmaze.waypoint_direction("umaze", xy, goal, key))
    np.testing.assert_allclose(d, np.array([0.1, 1.2]) / np.hypot(0.1, 1.2) * 10, rtol=1e-5)


# ------------------------------------------------------------------------------ relabelling

def test_relabel_and_stats_constructed():
    n, steps = 7, 3
    nobs = np.zeros((n, 29), np.float32)
    goal = np.array([0.0, 8.0])
    nobs[:, :2] = [[0, 0], [0, 7.6], [0.3, 8.3], [0, 0], [0, 0], [0, 8.5], [0, 0]]
    raw = dict(observations=np.zeros((n, 29), np.float32), actions=np.zeros((n, 8)),
               next_observations=nobs)
    out = antmaze_data.relabel(raw, goal, steps)
    np.testing.assert_array_equal(out["rewards"], [0, 1, 1, 0, 0, 1, 0])
    np.testing.assert_array_equal(out["terminals"], out["rewards"] > 0)
    np.testing.assert_array_equal(out["timeouts"], [0, 0, 1, 0, 0, 1, 1])
    st = antmaze_data.stats("antmaze-umaze", out)
    assert (st["episodes"], st["goal_episodes"], st["max_length"]) == (3, 2, 3)
    assert st["transitions"] == 7 and st["terminals"] == 3 and st["mean_return"] == 1.0
    assert st["behaviour_success"] == pytest.approx(200.0 / 3)     # 2 of 3 episodes
    # the same definition for a D4RL file's episode returns (experiments.train)
    assert antmaze_data.behaviour_success([0.0, 2.0, 0.0, 1.0]) == 50.0
    assert antmaze_data._chunk_len(1001) == 91


def test_collect_goes_on_from_the_groups_an_interrupted_build_saved(tmp_path, monkeypatch):
    """5 episodes of 5 steps in groups of 2 (a stand-in for the maze rollout): a collect cut in
    its third group leaves the first two saved, and the same tag rolls only the third and
    returns the uncut rows exactly; another tag (another build) rolls all three again."""
    runs = []

    def collect_fn(task, num_envs, chunk, hidden, max_geom_pairs, action_noise):
        def init(keys):
            return jax.vmap(lambda k: jax.random.normal(k, (antmaze.OBS_DIM,)))(keys)

        def run(params, s, keys, t0):
            runs.append(t0)
            steps = [s + i + 1.0 for i in range(chunk)]
            obs = jnp.stack([s] + steps[:-1])
            return steps[-1], dict(observations=obs, next_observations=jnp.stack(steps),
                                   actions=obs[..., :antmaze.ACTION_DIM], goals=obs[..., :2])
        return init, run

    monkeypatch.setattr(antmaze_data, "_collect_fn", collect_fn)
    kw = dict(task="antmaze-umaze", params=None, hidden=(8,), key=jax.random.PRNGKey(3),
              transitions=23, num_envs=2, episode_steps=5)
    full = antmaze_data.collect(**kw)
    assert full["observations"].shape == (23, antmaze.OBS_DIM) and len(runs) == 3
    part = str(tmp_path / "partial")

    def cut(done):
        if done > 20:   # the third group's rows
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        antmaze_data.collect(**kw, progress=cut, partial=part, tag="a")
    assert sorted(os.listdir(part)) == ["group_00000.npz", "group_00001.npz", "tag.txt"]
    del runs[:]
    found = []
    again = antmaze_data.collect(**kw, partial=part, tag="a", on_resume=found.append)
    assert len(runs) == 1 and found == [2] and set(again) == set(full)
    for k in full:
        np.testing.assert_array_equal(again[k], full[k])
    del runs[:]
    antmaze_data.collect(**kw, partial=part, tag="b", on_resume=found.append)
    assert len(runs) == 3 and found == [2] and open(os.path.join(part, "tag.txt")).read() == "b"


class _DirectionStandIn:
    """The direction task's shapes (29 obs, 8 actions), reward 1 per step, no termination."""

    def __init__(self, episode_length):
        self.episode_length = episode_length

    def reset(self, rng):
        from brax.envs.base import State
        z = jnp.zeros(())
        return State(pipeline_state=None, obs=0.05 * jax.random.normal(rng, (antmaze.OBS_DIM,)),
                     reward=z, done=z, metrics={},
                     info={"steps": z, "truncation": z, "terminal": z})

    def step(self, s, a):
        steps = s.info["steps"] + 1
        cut = (steps >= self.episode_length).astype(jnp.float32)
        obs = 0.9 * s.obs + 0.1 * jnp.concatenate([a, a, a, a[:5]])
        return s.replace(obs=obs, reward=jnp.ones(()), done=cut,
                         info={"steps": steps, "terminal": jnp.zeros(()), "truncation": cut})


def test_expert_trains_with_in_loop_evals_and_resumes_on_more_envs(tmp_path, monkeypatch):
    """--eval-groups 2, episode length 10, 4 envs: one evaluation every 5 iterations (20 env
    steps) after each group's first partial episode, each return 10 (reward 1 per step); a
    resume on 8 envs keeps the evaluations and records each curve row's envs."""
    from experiments import antmaze_expert
    monkeypatch.setattr(antmaze, "make_direction_env",
                        lambda cfg: _DirectionStandIn(cfg.episode_length))
    out = str(tmp_path)
    base = ["train", "--out", out, "--updates-per-iter", "1", "--batch-size", "8",
            "--warmup-steps", "8", "--hidden", "8", "8", "--chunk-iters", "5",
            "--episode-length", "10", "--eval-groups", "2", "--eval-episodes", "0",
            "--wall-seconds", "1e9"]
    assert antmaze_expert.main(base + ["--num-envs", "4", "--max-steps", "100"]) == 0
    rec = json.load(open(os.path.join(out, "ant_expert.json")))
    # group 1 first ends (partial) at iteration 5, frozen at env step 16; group 0 at 10 (36)
    assert [e["env_steps"] for e in rec["evals"]] == [16, 36, 56]
    assert all(e["eval_return"] == 10.0 and e["eval_std"] == 0.0 for e in rec["evals"])
    assert "eval_return_deterministic" not in rec and rec["env_steps"] == 100
    assert antmaze_expert.main(base + ["--num-envs", "8", "--max-steps", "300", "--resume"]) == 0
    rec = json.load(open(os.path.join(out, "ant_expert.json")))
    assert [e["env_steps"] for e in rec["evals"]][:3] == [16, 36, 56]
    assert len(rec["evals"]) > 3 and rec["evals"][3]["env_steps"] > 100
    assert {r["num_envs"] for r in rec["curve"]} == {4, 8} and rec["env_steps"] == 300


def test_expert_stops_before_a_chunk_that_would_end_past_its_wall_seconds(tmp_path, monkeypatch):
    """On a clock that start-up moves by 5 s and each chunk by 10 s, --wall-seconds 40 trains
    the chunks that end at 15, 25 and 35 s and stops: the next would end at 45 (counting from
    after start-up, as before, it would train two more, the last ending at 55)."""
    import types
    from experiments import antmaze_expert
    from qgdp_jax.data import behaviour_sac as sac
    monkeypatch.setattr(antmaze, "make_direction_env",
                        lambda cfg: _DirectionStandIn(cfg.episode_length))
    clock, ends = [0.0], []
    monkeypatch.setattr(antmaze_expert, "time", types.SimpleNamespace(time=lambda: clock[0]))
    real_make_sac = sac.make_sac

    def make_sac(*args, **kw):
        init, chunk, actor = real_make_sac(*args, **kw)

        def slow_init(key):
            clock[0] += 5.0
            return init(key)

        def slow_chunk(ts, n):
            out = chunk(ts, n)
            clock[0] += 10.0
            ends.append(clock[0])
            return out
        return slow_init, slow_chunk, actor

    monkeypatch.setattr(sac, "make_sac", make_sac)
    out = str(tmp_path)
    assert antmaze_expert.main(["train", "--out", out, "--updates-per-iter", "1",
                                "--batch-size", "8", "--warmup-steps", "8", "--hidden", "8",
                                "8", "--chunk-iters", "5", "--episode-length", "10",
                                "--eval-episodes", "0", "--num-envs", "4",
                                "--wall-seconds", "40"]) == 0
    assert ends == [15.0, 25.0, 35.0]
    rec = json.load(open(os.path.join(out, "ant_expert.json")))
    assert rec["env_steps"] == 3 * 5 * 4 and rec["curve"][-1]["env_steps"] == 60


def test_expert_cli_bad_input_exits_2(tmp_path, capsys):
    from experiments import antmaze_expert
    out = str(tmp_path)
    assert antmaze_expert.main(["evaluate", "--out", out, "--episodes", "0"]) == 2
    assert antmaze_expert.main(["evaluate", "--out", out, "--assets", out]) == 2
    assert antmaze_expert.main(["train", "--out", out, "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(e.startswith("error: ") for e in err)
    assert "ant_expert.npz: no such file" in err[1] and "--resume but no" in err[2]
    assert os.listdir(out) == []


# ------------------------------------------------------------------------------ MJX workers

def _physics(out):
    import jax
    import jax.numpy as jnp
    import mujoco
    from qgdp_jax.envs.gym_mjx import classic_rk4_step
    env = antmaze.AntMazeEnv("antmaze-umaze", episode_length=PHYS_EPISODE)
    reset_to, step = jax.jit(env.reset_to), jax.jit(env.step)
    res = {}
    # the ant against the wall below the start cell (y = -2 is its face)
    s = reset_to(jax.random.PRNGKey(1), jnp.array([0.0, -1.2]), jnp.array([0.0, 8.0]))
    m = antmaze.mj_model("umaze")
    d = mujoco.MjData(m)
    bare = antmaze.mj_model(None)
    d0 = mujoco.MjData(bare)     # C MuJoCo without the walls: what the walls change
    for dd, mm in ((d, m), (d0, bare)):
        dd.qpos[:] = np.asarray(s.pipeline_state.qpos)
        dd.qvel[:] = np.asarray(s.pipeline_state.qvel)
        mujoco.mj_forward(mm, dd)
    walls = antmaze.wall_geom_ids(m)
    rng = np.random.default_rng(0)
    errs, wall_contacts, obs_err, flags, wall_effect = [], 0, [], [], []
    for _ in range(PHYS_STEPS):
        a = rng.uniform(-1, 1, 8)
        s = step(s, jnp.asarray(a))
        classic_rk4_step(m, d, a, antmaze.FRAME_SKIP)
        classic_rk4_step(bare, d0, a, antmaze.FRAME_SKIP)
        wall_effect.append(float(np.abs(d.qpos - d0.qpos).max()))
        errs.append(float(np.abs(np.asarray(s.pipeline_state.qpos) - d.qpos).max()))
        wall_contacts += sum(int(d.contact[i].geom1 in walls or d.contact[i].geom2 in walls)
                             for i in range(d.ncon))
        ps = s.pipeline_state
        obs_err.append(float(np.abs(np.asarray(s.obs) - np.r_[np.asarray(ps.qpos)[:15],
                                                               np.asarray(ps.qvel)[:14]]).max()))
        flags.append([float(s.reward), float(s.info["terminal"]), float(s.info["truncation"]),
                      float(s.done)])
    res.update(qpos_err=errs, wall_contacts=wall_contacts, wall_effect=wall_effect, obs_err=obs_err,
               flags=flags, obs_shape=list(s.obs.shape))
    # goal reward and termination: a goal at the torso vs one 0.8 away
    s = reset_to(jax.random.PRNGKey(2), jnp.array([0.0, 8.0]), jnp.array([0.0, 8.0]))
    near = step(s, jnp.zeros(8))
    far = step(s.replace(info=dict(s.info, goal=jnp.array([0.8, 8.0], s.info["goal"].dtype))),
               jnp.zeros(8))
    res["near"] = [float(near.reward), float(near.info["terminal"]), float(near.done),
                   float(near.metrics["distance"])]
    res["far"] = [float(far.reward), float(far.info["terminal"]), float(far.done),
                  float(far.metrics["distance"])]
    # reset: origin + U(-0.1, 0.1), goal from the eval cell
    r = jax.jit(env.reset)(jax.random.PRNGKey(3))
    res["reset_xy"] = np.asarray(r.obs[:2]).tolist()
    res["reset_goal"] = np.asarray(r.info["goal"]).tolist()
    with open(out, "w") as f:
        json.dump(res, f)


def _dataset(out, tmp):
    import jax
    from qgdp_jax.data import generated as datasets
    from qgdp_jax.data import behaviour_sac as sac
    actor = sac.Actor(antmaze.ACTION_DIM, (16,))
    params = actor.init(jax.random.PRNGKey(0), np.zeros((1, antmaze.OBS_DIM)))
    flat = sac.params_to_numpy(params)
    os.makedirs(os.path.join(tmp, "assets"), exist_ok=True)
    np.savez(os.path.join(tmp, "assets", "ant_expert.npz"), hidden=np.array([16]),
             **{f"actor/{k}": v for k, v in flat.items()})
    kw = dict(transitions=10, episode_steps=6, assets=os.path.join(tmp, "assets"))
    task = "antmaze-umaze-diverse"
    path = antmaze_data.build(task, 0, tmp, num_envs=2, **kw)
    sha1 = open(path + ".sha256").read().split()[0]
    antmaze_data.build(task, 0, tmp, num_envs=2, force=True, **kw)
    sha2 = open(path + ".sha256").read().split()[0]
    raw = datasets.load_arrays(task, 0, tmp, build_missing=False, **kw)
    info = datasets.info(task, 0, tmp, build_missing=False, **kw)
    ds, ends = datasets.from_arrays(task, raw)
    import h5py
    with h5py.File(path, "r") as f:
        goal = [float(f.attrs["eval_goal_x"]), float(f.attrs["eval_goal_y"])]
    res = dict(sha_equal=sha1 == sha2, goal=goal, info=info, ds_size=int(ds.size),
               ends=np.asarray(ends).tolist(), relabel_goal=antmaze_data.relabel_goal(task, 0)
               .tolist(), **{k: np.asarray(v).tolist() for k, v in raw.items()})
    # the directional task: 4 steps, a new direction every 2
    denv = antmaze.make_direction_env(antmaze.DirectionConfig(resample_every=2,
                                                              episode_length=3))
    dstep = jax.jit(denv.step)
    st = jax.jit(denv.reset)(jax.random.PRNGKey(5))
    rows = []
    rng = np.random.default_rng(1)
    for _ in range(4):
        a = rng.uniform(-1, 1, 8).astype(np.float32)
        st2 = dstep(st, a)
        q0, q1 = np.asarray(st.pipeline_state.qpos), np.asarray(st2.pipeline_state.qpos)
        rows.append(dict(obs=np.asarray(st.obs).tolist(), qpos=q0.tolist(),
                         qvel=np.asarray(st.pipeline_state.qvel).tolist(),
                         direction=np.asarray(st.info["direction"]).tolist(),
                         next_direction=np.asarray(st2.info["direction"]).tolist(),
                         next_qpos=q1.tolist(), action=a.tolist(), reward=float(st2.reward),
                         terminal=float(st2.info["terminal"]),
                         truncation=float(st2.info["truncation"])))
        st = st2
    res["direction"] = rows
    # qGDP end to end on the built file through the CLI (tiny profile): the AntMaze TaskSpec's
    # settings, a grid scored in the MJX AntMaze env as 100 x success
    from experiments import train
    run_dir = os.path.join(tmp, "run")
    res["train_rc"] = train.main(["--task", task, "--dataset", path, "--profile", "tiny",
                                  "--run-dir", run_dir, "--no-progress"])
    with open(os.path.join(run_dir, "summary.json")) as f:
        res["summary"] = json.load(f)
    with open(os.path.join(run_dir, "grid", "grid.json")) as f:
        res["grid"] = json.load(f)
    with open(os.path.join(run_dir, "report.md")) as f:
        res["report"] = f.read()
    with open(out, "w") as f:
        json.dump(res, f)


@pytest.fixture(scope="module")
def workers(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("antmaze")
    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " + FAST_XLA).strip(),
               PYTHONPATH=os.pathsep.join([os.path.join(ROOT, "src"), ROOT,
                                           os.environ.get("PYTHONPATH", "")]))
    procs = {}
    for name, x64 in (("physics", "1"), ("dataset", "0")):
        procs[name] = subprocess.Popen(
            [sys.executable, __file__, name, str(tmp / f"{name}.json"), str(tmp)],
            env=dict(env, JAX_ENABLE_X64=x64), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True)
    out = {}
    for name, p in procs.items():
        log, _ = p.communicate(timeout=1500)
        assert p.returncode == 0, log[-3000:]
        with open(tmp / f"{name}.json") as f:
            out[name] = json.load(f)
    return out


@pytest.mark.long
def test_mjx_rollout_matches_c_mujoco_against_a_wall(workers):
    r = workers["physics"]
    assert r["wall_contacts"] > 0          # the rollout does touch the wall ...
    assert max(r["wall_effect"]) > 50 * QPOS_TOL   # ... and the wall changes its motion
    assert max(r["qpos_err"]) < QPOS_TOL, r["qpos_err"]


@pytest.mark.long
def test_observation_layout_goal_reward_termination_and_time_limit(workers):
    r = workers["physics"]
    assert r["obs_shape"] == [29]
    assert max(r["obs_err"]) == 0                # obs = qpos[:15] + qvel[:14]
    # goal far away: no reward; time limit at 3 steps (truncation, not terminal)
    assert r["flags"] == [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 1, 1], [0, 0, 1, 1],
                          [0, 0, 1, 1], [0, 0, 1, 1]]
    reward, terminal, done, dist = r["near"]
    assert (reward, terminal, done) == (1, 1, 1) and dist <= 0.5
    reward, terminal, done, dist = r["far"]
    assert (reward, terminal, done) == (0, 0, 0) and dist > 0.5
    assert np.all(np.abs(r["reset_xy"]) <= 0.1)
    assert 0 <= r["reset_goal"][0] <= 0.5 and 7 <= r["reset_goal"][1] <= 8.5


@pytest.mark.long
def test_dataset_protocol_reduced(workers):
    r = workers["dataset"]
    obs, nobs = np.array(r["observations"]), np.array(r["next_observations"])
    assert obs.shape == (10, 29) and np.array(r["actions"]).shape == (10, 8)
    assert np.abs(np.array(r["actions"])).max() <= 1.0
    # 6-step episodes, episode-major, the second one cut at 4 rows
    np.testing.assert_array_equal(np.flatnonzero(r["timeouts"]), [5, 9])
    np.testing.assert_allclose(obs[1:6], nobs[0:5], atol=1e-6)
    np.testing.assert_allclose(obs[7:10], nobs[6:9], atol=1e-6)
    # diverse: random starts (a non-goal free cell, D4RL's offset) and one goal per episode
    goals = np.array(r["infos/goal"])
    for e, (a, b) in enumerate(((0, 6), (6, 10))):
        assert np.all(goals[a:b] == goals[a])
        start = obs[a, :2]
        cells = np.array(antmaze.reset_cells("umaze"))
        c = np.stack([4 * cells[:, 1] - 4, 4 * cells[:, 0] - 4], 1)
        assert np.any(np.all((start >= np.maximum(c - 0.5, 0) - 1e-5)
                             & (start <= c + 0.5 + 1e-5), axis=1)), start
    assert not np.allclose(goals[0], goals[6])
    # relabelled against the stored eval goal (one draw of the umaze goal)
    np.testing.assert_allclose(r["goal"], r["relabel_goal"])
    near = np.linalg.norm(nobs[:, :2] - np.array(r["goal"]), axis=1) <= 0.5
    np.testing.assert_array_equal(np.array(r["rewards"]) > 0, near)
    np.testing.assert_array_equal(r["terminals"], near)
    assert r["sha_equal"]                       # same seed, same bytes
    assert r["info"]["transitions"] == 10 and r["info"]["episodes"] == 2
    assert r["ds_size"] == 10 and r["ends"][5] and r["ends"][9]


@pytest.mark.long
def test_direction_task(workers):
    rows = workers["dataset"]["direction"]
    for k, r in enumerate(rows):
        d = np.array(r["direction"])
        assert abs(np.linalg.norm(d) - 1) < 1e-5
        # obs = qpos[2:15] + qvel[:14] + 10 * direction
        np.testing.assert_allclose(r["obs"], np.r_[r["qpos"][2:15], r["qvel"][:14], 10 * d],
                                   atol=1e-5)
        vel = (np.array(r["next_qpos"][:2]) - np.array(r["qpos"][:2])) / 0.1
        healthy = 0.2 <= r["next_qpos"][2] <= 1.0
        want = vel @ d + 1.0 * healthy - 0.1 * np.sum(np.square(r["action"]))
        assert abs(r["reward"] - want) < 1e-4
        assert r["terminal"] == float(not healthy)
        same = np.allclose(r["next_direction"], d)
        assert same == (k % 2 == 0)     # redrawn after steps 2 and 4
    assert [r["truncation"] for r in rows] == [0, 0, 1, 1]


@pytest.mark.long
def test_qgdp_trains_and_is_scored_on_antmaze_through_the_cli(workers):
    r = workers["dataset"]
    assert r["train_rc"] == 0
    s, g = r["summary"], r["grid"]
    assert s["config"]["expectile"] == 0.9                # AntMaze's tau, not locomotion's 0.7
    # the data's behaviour: 100 x the share of its episodes with a reward (reaching the goal)
    rew, tout = np.array(r["rewards"]), np.array(r["timeouts"], bool)
    ends = np.flatnonzero(tout)
    starts = np.r_[0, ends[:-1] + 1]
    hit = np.add.reduceat(rew, starts) > 0
    assert s["behaviour_score"] == pytest.approx(100.0 * hit.mean())
    assert g["backend"] == "antmaze" and g["reference"] == "success"
    assert g["reference_note"] is None
    assert g["steps"] == 20                               # the tiny profile's, under umaze's 700
    for p in g["pairs"]:                                  # an episode scores 0 or 100
        scores = np.array(p["select"]["scores"])
        assert set(np.unique(scores)) <= {0.0, 100.0}, scores
    # the selected pairs again on fresh episodes (the tiny profile's 3 for AntMaze's 100)
    sel = g["selection"]["full_grid"]
    for name in ("oracle", "held_out"):
        f = s["grid"]["final"][name]
        assert (f["q"], f["guidance"], f["episodes"]) == (sel[name]["q"], sel[name]["guidance"], 3)
        assert len(f["per_seed"]) == 1 and f["mean"] == pytest.approx(f["per_seed"][0])
        assert 0.0 <= f["mean"] <= 100.0
    assert g["final"] == s["grid"]["final"]               # grid.json holds it too
    assert "fresh episodes per seed" in r["report"]


if __name__ == "__main__":   # worker processes of the ``workers`` fixture
    kind, out, tmp = sys.argv[1:4]
    _physics(out) if kind == "physics" else _dataset(out, tmp)
