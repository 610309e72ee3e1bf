"""experiments.bench_warp: MJX's JAX and Warp implementations side by side (the CLI's input
rules here; the rollouts under the long marker; the Warp parity only where warp is installed,
which the project's dependencies do not include)."""
import sys

import numpy as np
import pytest

from experiments import bench_warp


@pytest.mark.parametrize("argv, needle", [
    (["--impls", "cuda"], "unknown implementation 'cuda'"),
    (["--impls", "jax", "--parity-steps", "5"], "compares both implementations"),
    (["--impls", "jax", "--batch", "0"], "--batch"),
    (["--impls", "jax", "--parity-batch", "0"], "--parity-batch"),
    (["--envs", "humanoid"], "invalid choice"),
])
def test_bad_input_is_one_line_and_exit_2(argv, needle, capsys):
    assert bench_warp.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err


def test_warp_without_its_packages_is_refused_in_one_line(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "warp", None)   # import warp -> ImportError
    monkeypatch.setitem(sys.modules, "mujoco_warp", None)
    assert bench_warp.main(["--impls", "jax", "warp", "--envs", "hopper"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install warp-lang==1.19.0 mujoco-warp==4.0.0" in err[0]


@pytest.mark.long
def test_rollouts_are_the_same_for_one_key_and_nudged_states_drift():
    import jax
    run = bench_warp.make_rollout("hopper", "jax", batch=2, steps=6)
    a, b = (np.asarray(run(jax.random.PRNGKey(3))) for _ in range(2))
    assert a.shape == (6, 2, 6) and np.array_equal(a, b)      # (steps, worlds, nq)
    assert not np.allclose(a[:, 0], a[:, 1])                  # two different worlds
    nudged = np.asarray(bench_warp.make_rollout("hopper", "jax", 2, 6, 1e-3)(
        jax.random.PRNGKey(3)))
    gap = np.abs(nudged - a).max(axis=(1, 2))
    assert 0 < gap[0] < 0.01
    r = bench_warp.speed("hopper", "jax", batch=2, steps=6, repeats=1)
    assert r["env_steps_per_s"] > 0 and len(r["walls_s"]) == 1


@pytest.mark.long
def test_warp_follows_jax_on_hopper():
    pytest.importorskip("mujoco_warp")
    r = bench_warp.parity("hopper", batch=2, steps=20)
    assert r["max_qpos_gap"] < 1e-4, r["qpos_gap"]


def test_mazes_are_the_ant_in_walls_at_five_frames_and_not_a_default():
    ant, ant_skip = bench_warp._model("ant")
    maze, maze_skip = bench_warp._model("antmaze-umaze")
    assert (ant_skip, maze_skip) == (5, 5)
    assert maze.nq == 15 and maze.nu == 8                    # the D4RL ant's joints and motors
    assert maze.ngeom > ant.ngeom                            # plus the maze's wall boxes
    assert set(bench_warp.MAZES).isdisjoint(bench_warp.LOCOMOTION)
    # the default --envs stay the locomotion four; a maze is asked for by name
    assert bench_warp.main(["--envs", "antmaze-tiny", "--impls", "jax"]) == 2


def test_maze_worlds_start_by_a_wall_and_a_step_against_it_is_flagged():
    from qgdp_jax.envs import antmaze
    m, _ = bench_warp._model("antmaze-umaze")
    q = bench_warp.start_qpos("antmaze-umaze", m)
    assert tuple(q[:2]) == bench_warp.MAZE_START_XY and np.array_equal(q[2:], m.qpos0[2:])
    assert np.array_equal(bench_warp.start_qpos("ant", m), m.qpos0)   # locomotion: qpos0
    for maze in ("umaze", "medium", "large"):   # the wall 1 m beyond the start, in every maze
        assert (0, 1) in antmaze.wall_cells(maze) and antmaze.start_cell(maze) == (1, 1)
        assert tuple(antmaze.cell_xy(maze, 0, 1)) == (0.0, -4.0)   # box to y = -4 + 2
    # the ant at the origin touches no wall; pushed against the wall face at y = -2, it does
    near = q.copy()
    far = np.array(m.qpos0, np.float64)
    near[1] = -2.0 + 0.25 + 0.05          # torso sphere (radius 0.25) 5 cm from the face
    near[2] = 0.3                         # low: the legs splay out into the wall
    states = np.stack([far, near, far])
    still, act = np.zeros((3, m.nv)), np.zeros((3, m.nu))
    nxt, touched = bench_warp.c_one_step("antmaze-umaze", states, still, act)
    assert touched.tolist() == [False, True, False] and nxt.shape == (3, m.nq)
    # the wall holds the torso off: the step ends no nearer to the face than it began
    assert nxt[1, 1] >= near[1] - 1e-3
    ant, _ = bench_warp._model("ant")
    assert bench_warp.c_one_step("ant", ant.qpos0[None], np.zeros((1, ant.nv)),
                                 np.zeros((1, ant.nu)))[1] is None


@pytest.mark.long
@pytest.mark.parametrize("env", ["hopper", "halfcheetah"])   # RK4 and Euler
def test_c_one_step_is_where_mjx_jax_steps_to(env):
    import jax
    m, _ = bench_warp._model(env)
    rng = np.random.default_rng(0)
    q = bench_warp.start_qpos(env, m) + 0.01 * rng.standard_normal((3, m.nq))
    v = 0.1 * rng.standard_normal((3, m.nv))
    a = rng.uniform(-1, 1, (3, m.nu))
    c, touched = bench_warp.c_one_step(env, q, v, a)
    j = np.asarray(bench_warp.make_one_step(env, "jax", 3)(q, v, a), np.float64)
    assert c.shape == (3, m.nq) and np.abs(c - q).max() > 1e-3        # the states did move
    assert np.abs(c - j).max() < 1e-4                                  # float32 MJX: the same
    # a wrong action is another step: the comparison can tell
    assert np.abs(bench_warp.c_one_step(env, q, v, -a)[0] - j).max() > 1e-3
    assert touched is None


@pytest.mark.long
def test_parity_reports_each_step_against_c_mujoco_with_and_without_c_frames():
    pytest.importorskip("mujoco_warp")
    r = bench_warp.parity("hopper", batch=2, steps=5)
    vs_c = r["one_step_vs_c"]
    assert set(vs_c) == {"jax", "warp", bench_warp.JAX_C_FRAMES}
    assert all(g["max"] < 1e-3 and "max_touching_wall" not in g for g in vs_c.values())
    assert r["wall_contact_states"] is None


def test_a_maze_without_its_filter_is_the_same_model_but_the_numeric():
    m, _ = bench_warp._model("antmaze-umaze")
    u, _ = bench_warp._model("antmaze-umaze", all_pairs=True)
    assert (u.ngeom, u.nq, u.nu) == (m.ngeom, m.nq, m.nu)
    assert m.numeric_data[0] == 16 and u.nnumeric == m.nnumeric - 1   # init_qpos stays
