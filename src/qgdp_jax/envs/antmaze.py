"""D4RL's AntMaze tasks in MJX (pure JAX, jit/vmap-able): mazes, task semantics, BFS waypoints.

    env = make_antmaze_env("antmaze-medium-play")      # reset(rng) -> State, step(state, a)
    s = env.reset(jax.random.key(0)); s = env.step(s, jnp.zeros(8))
    s.obs          # (29,) = qpos[:15] + qvel[:14] (torso xyz, quaternion, 8 joints; 14 velocities)
    s.info["goal"] # (2,) the evaluation goal of this episode (v2: redrawn on every reset)

Geometry (D4RL ``maze_env.MazeEnv`` with ``maze_size_scaling=4``, ``maze_height=0.5``): map cell
(i, j) is centred at x = 4 (j - j_R), y = 4 (i - i_R), where (i_R, j_R) is the ``R`` cell (1, 1)
in all three maps, so R is the origin; every wall cell is a box of half-size (2, 2, 1) centred
at z = 1. The ant is D4RL's (``assets/antmaze/ant.xml``: timestep 0.02, RK4, 5 frames per
action, motors gear 30 on actions in [-1, 1], geom margin 0.01), starting at the origin with
z = 0.75 plus D4RL's reset noise (U(-0.1, 0.1) on qpos, 0.1 N(0, 1) on qvel).

Task (D4RL ``GoalReachingEnv`` with ``eval=True``, ``reward_type='sparse'``): reward 1 when the
torso's (x, y) = qpos[:2] after the step is within 0.5 of the goal, and the episode ends there
(``info['terminal']``); it is cut after 700 steps (umaze) or 1000 (medium, large)
(``info['truncation']``). Nothing else ends it (D4RL's ant never terminates on height in the
maze). The goal is the evaluation cell's position with D4RL's noise, per axis
``max(c - 1 + U(0, 1) + U(0, 0.5), 0)`` (``MazeEnv.goal_sampler``): ``version="v2"`` draws it
on every reset, ``"v0"`` once per env (``goal_seed``). Normalized score = 100 x success rate.

MJX collides every wall box with the ant's sphere and capsules; the numeric custom
``max_geom_pairs`` (declared first: MJX 3.17 reads ``numeric_data`` at the numeric's id)
keeps only the nearest pairs per collider (by bounding spheres), which makes the maze cheap.

``next_cell_table`` precomputes D4RL's BFS waypoint (``MazeEnv._get_best_next_rowcol``) for
every (goal cell, robot cell); ``waypoint_direction`` is the jittable navigation rule of D4RL's
``create_navigation_policy``; ``make_direction_env`` is the directional locomotion task that
trains the goal-reaching ant. Every deliberate difference from D4RL: docs/antmaze.md.
"""

from __future__ import annotations

import functools
import os
import xml.etree.ElementTree as ET
from collections import deque
from importlib import resources
from typing import NamedTuple

import numpy as np

from qgdp_jax.envs.registry import EnvError, TaskSpec, register_task

CELL = 4.0                  # maze_size_scaling
WALL_HALF = (2.0, 2.0, 1.0)  # 0.5 * scaling, 0.5 * scaling, maze_height / 2 * scaling
GOAL_RADIUS = 0.5
FRAME_SKIP = 5
OBS_DIM = 29
ACTION_DIM = 8
DEFAULT_MAX_GEOM_PAIRS = 16
DIRECTION_NORM = 10.0       # D4RL scales the waypoint direction to norm 10 for the ant policy

# 1 wall, 0 free, R start, G goal (D4RL maze_env: U_MAZE, BIG_MAZE, HARDEST_MAZE).
MAZES = {
    "umaze": ("11111", "1R001", "11101", "1G001", "11111"),
    "medium": ("11111111", "1R011001", "100100G1", "11000111", "10010001", "1G100101",
               "10001G01", "11111111"),
    "large": ("111111111111", "1R0001G00001", "101101010101", "10000G0100G1", "101111011101",
              "10G101000001", "110101010111", "1001G0G10G01", "111111111111"),
}


class AntMazeTask(NamedTuple):
    """One D4RL AntMaze task: its maze, episode length, evaluation goal cell, how its dataset
    was collected (``multi_start``: random start cells; ``multi_goal``: goals from every free
    cell instead of the G cells) and the training settings the issue lists for it."""

    name: str
    maze: str
    episode_length: int
    eval_cell: tuple       # (row, col) of the evaluation goal (D4RL *_TEST maps)
    multi_start: bool
    multi_goal: bool
    d4rl_id: str
    dql_eta: float
    dql_grad_norm: float
    dql_max_q_backup: bool


# The one table of task facts (names, D4RL ids, episode lengths, goal cells, dataset protocol,
# DQL's eta / grad norm / max-Q backup); IQL/qGDP: expectile 0.9, IQL reward r - 1 (all six).
TASKS = {t.name: t for t in (
    AntMazeTask("antmaze-umaze", "umaze", 700, (3, 1), False, False, "antmaze-umaze-v2",
                0.5, 2.0, False),
    AntMazeTask("antmaze-umaze-diverse", "umaze", 700, (3, 1), True, True,
                "antmaze-umaze-diverse-v2", 2.0, 3.0, True),
    AntMazeTask("antmaze-medium-play", "medium", 1000, (6, 6), True, False,
                "antmaze-medium-play-v2", 2.0, 2.0, True),
    AntMazeTask("antmaze-medium-diverse", "medium", 1000, (6, 6), True, True,
                "antmaze-medium-diverse-v2", 3.0, 1.0, True),
    AntMazeTask("antmaze-large-play", "large", 1000, (7, 9), True, False,
                "antmaze-large-play-v2", 4.5, 10.0, True),
    AntMazeTask("antmaze-large-diverse", "large", 1000, (7, 9), True, True,
                "antmaze-large-diverse-v2", 3.5, 7.0, True),
)}
TASK_NAMES = tuple(TASKS)
EXPECTILE = 0.9


class AntMazeError(EnvError):
    """Unknown maze/task name or bad argument (one-line message)."""


def is_task(name: str) -> bool:
    return str(name).startswith("antmaze-")


def get_task(name: str) -> AntMazeTask:
    """The task ``name``; a trailing D4RL version (``-v0``, ``-v2``) is accepted and dropped."""
    import re
    base = re.sub(r"-v\d+$", "", str(name).strip())
    if base not in TASKS:
        raise AntMazeError(f"unknown AntMaze task {name!r}; known: {', '.join(TASK_NAMES)}")
    return TASKS[base]


def _check_maze(maze: str) -> str:
    if maze not in MAZES:
        raise AntMazeError(f"unknown maze {maze!r}; known: {', '.join(MAZES)}")
    return maze


# ------------------------------------------------------------------------------ maze geometry

def maze_map(maze: str) -> np.ndarray:
    """(H, W) array of the map's characters ('1', '0', 'R', 'G')."""
    return np.array([list(r) for r in MAZES[_check_maze(maze)]])


def start_cell(maze: str) -> tuple[int, int]:
    (i,), (j,) = np.nonzero(maze_map(maze) == "R")
    return int(i), int(j)


def cell_xy(maze: str, i, j) -> np.ndarray:
    """Centre (x, y) of cell (i, j): x = 4 (j - j_R), y = 4 (i - i_R)."""
    ri, rj = start_cell(maze)
    return np.array([CELL * (j - rj), CELL * (i - ri)], np.float64)


def wall_cells(maze: str) -> list[tuple[int, int]]:
    m = maze_map(maze)
    return [(int(i), int(j)) for i, j in zip(*np.nonzero(m == "1"))]


def free_cells(maze: str) -> list[tuple[int, int]]:
    """Cells the ant can stand in (0, R, G), row-major (D4RL's ``valid_cells`` order)."""
    m = maze_map(maze)
    return [(int(i), int(j)) for i, j in zip(*np.nonzero(m != "1"))]


def goal_cells(maze: str) -> list[tuple[int, int]]:
    m = maze_map(maze)
    return [(int(i), int(j)) for i, j in zip(*np.nonzero(m == "G"))]


def reset_cells(maze: str) -> list[tuple[int, int]]:
    """Cells of D4RL's ``non_zero_reset`` starts: free cells except the G cells (D4RL's reset
    map turns G into walls)."""
    m = maze_map(maze)
    return [(int(i), int(j)) for i, j in zip(*np.nonzero((m == "0") | (m == "R")))]


def xy_to_rowcol(maze: str, xy):
    """D4RL's ``MazeEnv._xy_to_rowcol`` (numpy or jax arrays, last axis (x, y)): coordinates
    are clamped to >= 1e-4, then row = floor((y + 4 i_R + 1) / 4), col likewise. D4RL's cells
    for navigation are thus offset by 1 m from the geometric ones (kept: the datasets' paths
    follow it). Returns int32 (row, col) on the last axis."""
    ri, rj = start_cell(maze)
    xp = _xp(xy)
    x = xp.maximum(xy[..., 0], 1e-4)
    y = xp.maximum(xy[..., 1], 1e-4)
    row = xp.floor((y + CELL * ri + 0.25 * CELL) / CELL).astype(xp.int32)
    col = xp.floor((x + CELL * rj + 0.25 * CELL) / CELL).astype(xp.int32)
    h, w = maze_map(maze).shape
    return xp.stack([xp.clip(row, 0, h - 1), xp.clip(col, 0, w - 1)], -1)


def _xp(x):
    import jax
    if isinstance(x, jax.Array):   # tracers included
        import jax.numpy as jnp
        return jnp
    return np


# ------------------------------------------------------------------------------ XML

def ant_xml_path() -> str:
    return str(resources.files("qgdp_jax").joinpath("assets/antmaze/ant.xml"))


def maze_xml(maze: str | None, max_geom_pairs: int | None = DEFAULT_MAX_GEOM_PAIRS) -> str:
    """The MJCF of D4RL's ant in ``maze`` (None: the ant on the bare floor).

    A ``<custom>`` block with the numeric ``max_geom_pairs`` first (None: no limit), then
    D4RL's unused ``init_qpos`` numeric, is inserted at the top; one box per wall cell,
    ``block_i_j``, is appended to the worldbody after the ant as D4RL does (contype and
    conaffinity 1, the default geom class otherwise)."""
    tree = ET.parse(ant_xml_path())
    root = tree.getroot()
    custom = ET.Element("custom")
    if max_geom_pairs is not None:
        if int(max_geom_pairs) < 1:
            raise AntMazeError(f"max_geom_pairs must be >= 1, got {max_geom_pairs}")
        ET.SubElement(custom, "numeric", name="max_geom_pairs", data=str(int(max_geom_pairs)))
    ET.SubElement(custom, "numeric", name="init_qpos",
                  data="0.0 0.0 0.55 1.0 0.0 0.0 0.0 0.0 1.0 0.0 -1.0 0.0 -1.0 0.0 1.0")
    root.insert(2, custom)   # after <compiler> and <option>
    if maze is not None:
        world = root.find("worldbody")
        for i, j in wall_cells(maze):
            x, y = cell_xy(maze, i, j)
            ET.SubElement(world, "geom", name=f"block_{i}_{j}", type="box",
                          pos=f"{x:g} {y:g} {WALL_HALF[2]:g}",
                          size=" ".join(f"{s:g}" for s in WALL_HALF),
                          contype="1", conaffinity="1", rgba="0.7 0.5 0.3 1.0")
    return ET.tostring(root, encoding="unicode")


@functools.lru_cache(maxsize=None)
def mj_model(maze: str | None, max_geom_pairs: int | None = DEFAULT_MAX_GEOM_PAIRS):
    """The C MuJoCo model of ``maze_xml(maze, max_geom_pairs)`` (cached)."""
    import mujoco
    return mujoco.MjModel.from_xml_string(maze_xml(maze, max_geom_pairs))


def wall_geom_ids(model) -> frozenset:
    """The geom ids of a maze model's wall boxes (``maze_xml``'s ``block_i_j``)."""
    import mujoco
    return frozenset(g for g in range(model.ngeom)
                     if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "")
                     .startswith("block_"))


# ------------------------------------------------------------------------------ goals, starts

def goal_noise_xy(maze: str, cell, u1, u2):
    """D4RL's ``goal_sampler`` position of ``cell`` for uniforms u1, u2 in [0, 1)^2:
    max(centre - 1 + u1 + 0.5 u2, 0) per axis (``_rowcol_to_xy(add_random_noise=True)`` then
    ``+ U(0, 0.5) * 0.25 * scaling``, clamped at 0 as D4RL does)."""
    xp = _xp(u1)
    c = cell_center(maze, cell)
    return xp.maximum(c - 0.125 * CELL + CELL * 0.25 * u1 - 0.125 * CELL + 0.25 * CELL * 0.5 * u2,
                      0.0)


def cell_center(maze: str, cell):
    """(x, y) centre of ``cell`` = (row, col) (int arrays allowed; jax or numpy)."""
    ri, rj = start_cell(maze)
    xp = _xp(cell)
    cell = xp.asarray(cell)
    return xp.stack([CELL * (cell[..., 1] - rj), CELL * (cell[..., 0] - ri)], -1).astype(
        xp.float32 if xp is not np else np.float64)


def sample_goal(maze: str, cells: np.ndarray, key):
    """A D4RL goal: a uniformly drawn row of ``cells`` (K, 2), with ``goal_noise_xy``."""
    import jax
    import jax.numpy as jnp
    kc, k1, k2 = jax.random.split(key, 3)
    cells = jnp.asarray(cells, jnp.int32)
    cell = cells[jax.random.randint(kc, (), 0, cells.shape[0])]
    return goal_noise_xy(maze, cell, jax.random.uniform(k1, (2,)), jax.random.uniform(k2, (2,)))


def sample_start(maze: str, key):
    """D4RL's ``_get_reset_location`` (``non_zero_reset``): a uniform cell of ``reset_cells``,
    position max(centre - 0.5 + U(0, 1), 0) per axis."""
    import jax
    import jax.numpy as jnp
    cells = jnp.asarray(reset_cells(maze), jnp.int32)
    kc, ku = jax.random.split(key)
    cell = cells[jax.random.randint(kc, (), 0, cells.shape[0])]
    c = cell_center(maze, cell)
    return jnp.maximum(c - 0.125 * CELL + 0.5 * 0.5 * CELL * jax.random.uniform(ku, (2,)), 0.0)


def eval_goal(task: str, key):
    """The evaluation goal of ``task`` for ``key`` (one draw of D4RL's noisy goal)."""
    t = get_task(task)
    return sample_goal(t.maze, np.array([t.eval_cell]), key)


# ------------------------------------------------------------------------------ BFS waypoints

def _bfs_next(m: np.ndarray, current: tuple, target: tuple):
    """D4RL's ``_get_best_next_rowcol`` search: level-by-level from the target, neighbours in
    the order left, right, down, up, the first visited cell adjacent to ``current`` wins.
    None when ``current`` cannot be reached."""
    if current == target:
        return target
    h, w = m.shape
    visited = set()
    level = [target]
    while level:
        nxt = []
        for rc in level:
            visited.add(rc)
            r, c = rc
            for n in ((r, c - 1), (r, c + 1), (r + 1, c), (r - 1, c)):
                if n == current:
                    return rc
                if not (0 <= n[0] < h and 0 <= n[1] < w) or m[n] == "1" or n in visited:
                    continue
                nxt.append(n)
        level = nxt
    return None


@functools.lru_cache(maxsize=None)
def next_cell_table(maze: str) -> np.ndarray:
    """(H, W, H, W, 2) int32: [goal row, goal col, robot row, robot col] -> the next cell to aim
    at (D4RL's BFS rule). Robot cells may be walls (D4RL's offset ``xy_to_rowcol`` maps some
    free positions to wall cells; the BFS still answers for them); unreachable pairs and wall
    goal cells give the robot's own cell."""
    m = maze_map(maze)
    h, w = m.shape
    out = np.zeros((h, w, h, w, 2), np.int32)
    for gi in range(h):
        for gj in range(w):
            for ri in range(h):
                for rj in range(w):
                    nxt = None if m[gi, gj] == "1" else _bfs_next(m, (ri, rj), (gi, gj))
                    out[gi, gj, ri, rj] = nxt if nxt is not None else (ri, rj)
    return out


def bfs_path(maze: str, start: tuple, goal: tuple, max_len: int = 1000) -> list[tuple]:
    """Cells visited by following ``next_cell_table`` from ``start`` until ``goal``."""
    table = next_cell_table(maze)
    path = [tuple(start)]
    while path[-1] != tuple(goal) and len(path) < max_len:
        path.append(tuple(int(v) for v in table[goal[0], goal[1], path[-1][0], path[-1][1]]))
        if path[-1] == path[-2]:
            break
    return path


def waypoint_direction(maze: str, xy, goal, key):
    """D4RL's navigation rule (``create_navigation_policy``), jittable: the robot and goal cells
    by ``xy_to_rowcol``; if the BFS's next cell is the goal's, aim at the goal itself, else at
    the next cell's D4RL position with noise, centre - 1 + U(0, 1) per axis; returns the
    direction to it scaled to norm ``DIRECTION_NORM`` (what D4RL feeds its ant policy)."""
    import jax
    import jax.numpy as jnp
    table = jnp.asarray(next_cell_table(maze))
    rc = xy_to_rowcol(maze, xy)
    gc = xy_to_rowcol(maze, goal)
    nxt = table[gc[0], gc[1], rc[0], rc[1]]
    aim = cell_center(maze, nxt) - 0.25 * CELL + 0.25 * CELL * jax.random.uniform(key, (2,))
    aim = jnp.where(jnp.all(nxt == gc), goal, aim)
    d = aim - xy
    return d / jnp.maximum(jnp.linalg.norm(d), 1e-8) * DIRECTION_NORM


def policy_input(obs, direction):
    """The goal-reaching ant's input: obs[2:] (27-d, no x/y) + the 2-d scaled direction."""
    import jax.numpy as jnp
    return jnp.concatenate([obs[..., 2:], direction], -1)


# ------------------------------------------------------------------------------ MJX physics

class _AntPhysics:
    """The D4RL ant (in ``maze`` or on the bare floor) in MJX: init and 5-frame steps."""

    def __init__(self, maze: str | None, max_geom_pairs: int | None, c_contact_frames: bool):
        from mujoco import mjx
        self.maze = None if maze is None else _check_maze(maze)
        self.max_geom_pairs = max_geom_pairs
        self.c_contact_frames = bool(c_contact_frames)
        self.mj_model = mj_model(self.maze, max_geom_pairs)
        self.sys = mjx.put_model(self.mj_model, impl="jax")
        self.dt = float(self.mj_model.opt.timestep) * FRAME_SKIP
        self.init_qpos = np.array(self.mj_model.qpos0, np.float64)
        self.nq, self.nv = int(self.mj_model.nq), int(self.mj_model.nv)
        self.action_size = ACTION_DIM
        self.observation_size = OBS_DIM

    @property
    def unwrapped(self):
        return self

    @property
    def backend(self) -> str:
        return "mjx-antmaze"

    def _frames(self):
        from qgdp_jax.envs.gym_mjx import c_plane_capsule_frames
        return c_plane_capsule_frames(self.c_contact_frames)

    def pipeline_init(self, qpos, qvel):
        import jax.numpy as jnp
        from mujoco import mjx
        d = mjx.make_data(self.sys)
        qpos = jnp.asarray(qpos, d.qpos.dtype)
        d = d.replace(qpos=qpos, qvel=jnp.asarray(qvel, d.qpos.dtype))
        with self._frames():
            d = mjx.forward(self.sys, d)
        return d.replace(qpos=qpos)   # mujoco-py's set_state leaves the raw quaternion in qpos

    def pipeline_step(self, d, action):
        import jax
        import jax.numpy as jnp
        from mujoco import mjx
        d = d.replace(ctrl=jnp.asarray(action).astype(d.qpos.dtype))
        with self._frames():
            return jax.lax.fori_loop(0, FRAME_SKIP, lambda _, dd: mjx.step(self.sys, dd), d)

    def reset_noise(self, key):
        """D4RL's ``reset_model``: qpos0 + U(-0.1, 0.1), qvel 0.1 N(0, 1)."""
        import jax
        import jax.numpy as jnp
        k1, k2 = jax.random.split(key)
        dtype = jnp.result_type(float)
        qpos = jnp.asarray(self.init_qpos, dtype) + jax.random.uniform(
            k1, (self.nq,), dtype, -0.1, 0.1)
        qvel = 0.1 * jax.random.normal(k2, (self.nv,), dtype)
        return qpos, qvel


def maze_obs(d):
    import jax.numpy as jnp
    return jnp.concatenate([d.qpos[:15], d.qvel[:14]])


class AntMazeEnv(_AntPhysics):
    """One AntMaze task in MJX with D4RL's evaluation semantics (see the module docstring).

    ``reset(rng)`` / ``step(state, action)`` (``brax.envs.base.State``), pure; ``info``: ``goal``
    (2,), ``steps``, ``terminal`` (goal reached: episode over), ``truncation`` (time limit and
    not terminal). ``reset_to(rng, xy, goal)`` starts at a given (x, y) (None: D4RL's origin
    noise) and goal; dataset collection uses it with ``terminate_at_goal=False``."""

    def __init__(self, task: str, version: str = "v2", goal_seed: int = 0,
                 episode_length: int | None = None, max_geom_pairs: int | None =
                 DEFAULT_MAX_GEOM_PAIRS, terminate_at_goal: bool = True,
                 c_contact_frames: bool = True):
        self.task = get_task(task)
        if version not in ("v0", "v2"):
            raise AntMazeError(f"version must be v0 or v2, got {version!r}")
        super().__init__(self.task.maze, max_geom_pairs, c_contact_frames)
        self.version = version
        self.episode_length = int(episode_length or self.task.episode_length)
        if self.episode_length < 1:
            raise AntMazeError(f"episode_length must be >= 1, got {self.episode_length}")
        self.terminate_at_goal = bool(terminate_at_goal)
        self.fixed_goal = None
        if version == "v0":   # one goal per env, as D4RL's v0 envs draw it at construction
            import jax
            self.fixed_goal = np.asarray(jax.device_get(
                eval_goal(self.task.name, jax.random.PRNGKey(goal_seed))), np.float64)

    def _state(self, d, goal):
        import jax.numpy as jnp
        from brax.envs.base import State
        dtype = d.qpos.dtype
        zero = jnp.zeros((), dtype)
        info = {"goal": jnp.asarray(goal, dtype), "steps": zero, "truncation": zero,
                "terminal": zero}
        return State(pipeline_state=d, obs=maze_obs(d), reward=zero, done=zero,
                     metrics={"distance": jnp.linalg.norm(d.qpos[:2] - info["goal"])},
                     info=info)

    def reset_to(self, rng, xy=None, goal=None):
        import jax
        kn, kg = jax.random.split(rng)
        qpos, qvel = self.reset_noise(kn)
        if xy is not None:
            qpos = qpos.at[:2].set(xy)
        if goal is None:
            goal = (self.fixed_goal if self.fixed_goal is not None
                    else eval_goal(self.task.name, kg))
        return self._state(self.pipeline_init(qpos, qvel), goal)

    def reset(self, rng):
        return self.reset_to(rng)

    def step(self, state, action):
        import jax.numpy as jnp
        d = self.pipeline_step(state.pipeline_state, action)
        dtype = d.qpos.dtype
        goal = state.info["goal"]
        dist = jnp.linalg.norm(d.qpos[:2] - goal)
        reached = (dist <= GOAL_RADIUS).astype(dtype)
        terminal = reached if self.terminate_at_goal else jnp.zeros((), dtype)
        steps = state.info["steps"] + 1
        cut = (steps >= self.episode_length).astype(dtype)
        info = dict(state.info, steps=steps, terminal=terminal, truncation=cut * (1 - terminal))
        return state.replace(pipeline_state=d, obs=maze_obs(d), reward=reached,
                             done=jnp.maximum(terminal, cut), metrics={"distance": dist},
                             info=info)


def make_antmaze_env(task: str, **kw) -> AntMazeEnv:
    return AntMazeEnv(task, **kw)


def normalized_score(returns):
    """100 x mean success (D4RL's antmaze reference scores are 0 and 1)."""
    r = np.asarray(returns, np.float64)
    out = 100.0 * r
    return float(out) if out.ndim == 0 else out


# ------------------------------------------------------------------------------ directional task

class DirectionConfig(NamedTuple):
    """The directional locomotion task that trains the goal-reaching ant."""

    episode_length: int = 1000
    resample_every: int = 100       # steps between new goal directions
    healthy_z: tuple = (0.2, 1.0)   # D4RL ant's healthy torso height; outside ends the episode
    healthy_reward: float = 1.0
    ctrl_cost_weight: float = 0.1


class AntDirectionEnv(_AntPhysics):
    """The D4RL ant on the bare floor, rewarded for velocity along a goal direction.

    obs (29,) = ``policy_input(maze_obs, 10 * unit direction)``, the input the maze controller
    gives the trained policy. reward = v_xy . direction + healthy_reward - ctrl_cost_weight
    |a|^2 (v from the torso's x/y before and after the step over dt = 0.1); a new uniformly
    random direction every ``resample_every`` steps; ``info['terminal']`` when the torso z
    leaves ``healthy_z``; cut at ``episode_length`` (``info['truncation']``)."""

    def __init__(self, cfg: DirectionConfig = DirectionConfig(), c_contact_frames: bool = True):
        super().__init__(None, None, c_contact_frames)
        if cfg.resample_every < 1 or cfg.episode_length < 1:
            raise AntMazeError("resample_every and episode_length must be >= 1")
        self.cfg = cfg
        self.episode_length = cfg.episode_length

    @staticmethod
    def _direction(key):
        import jax
        import jax.numpy as jnp
        th = jax.random.uniform(key, (), minval=0.0, maxval=2 * jnp.pi)
        return jnp.stack([jnp.cos(th), jnp.sin(th)])

    def _obs(self, d, direction):
        return policy_input(maze_obs(d), DIRECTION_NORM * direction)

    def reset(self, rng):
        import jax
        import jax.numpy as jnp
        from brax.envs.base import State
        kn, kd, kk = jax.random.split(rng, 3)
        d = self.pipeline_init(*self.reset_noise(kn))
        dtype = d.qpos.dtype
        zero = jnp.zeros((), dtype)
        direction = self._direction(kd).astype(dtype)
        info = {"direction": direction, "key": kk, "steps": zero, "truncation": zero,
                "terminal": zero}
        return State(pipeline_state=d, obs=self._obs(d, direction), reward=zero, done=zero,
                     metrics={"velocity": zero}, info=info)

    def step(self, state, action):
        import jax
        import jax.numpy as jnp
        c = self.cfg
        d0 = state.pipeline_state
        d = self.pipeline_step(d0, action)
        dtype = d.qpos.dtype
        direction = state.info["direction"]
        vel = jnp.dot((d.qpos[:2] - d0.qpos[:2]) / self.dt, direction)
        z = d.qpos[2]
        healthy = (c.healthy_z[0] <= z) & (z <= c.healthy_z[1]) & jnp.all(
            jnp.isfinite(d.qpos))
        a = jnp.asarray(action)
        reward = vel + c.healthy_reward * healthy - c.ctrl_cost_weight * jnp.sum(a * a)
        steps = state.info["steps"] + 1
        key, kd = jax.random.split(state.info["key"])
        new_dir = (steps % c.resample_every) == 0
        direction = jnp.where(new_dir, self._direction(kd).astype(dtype), direction)
        terminal = (~healthy).astype(dtype)
        cut = (steps >= self.episode_length).astype(dtype)
        info = dict(state.info, direction=direction, key=key, steps=steps, terminal=terminal,
                    truncation=cut * (1 - terminal))
        return state.replace(pipeline_state=d, obs=self._obs(d, direction),
                             reward=reward.astype(dtype), done=jnp.maximum(terminal, cut),
                             metrics={"velocity": vel}, info=info)


def make_direction_env(cfg: DirectionConfig = DirectionConfig(), **kw) -> AntDirectionEnv:
    return AntDirectionEnv(cfg, **kw)


# ------------------------------------------------------------------------------ expert artefact

def expert_path(assets: str | None = None) -> str:
    if assets is not None:
        return os.path.join(assets, "ant_expert.npz")
    return str(resources.files("qgdp_jax").joinpath("assets/antmaze/ant_expert.npz"))


def load_expert(assets: str | None = None) -> dict:
    """The goal-reaching ant: ``params`` (flax dict), ``hidden``, ``path``, ``sha256``."""
    from qgdp_jax.data import behaviour_sac as sac
    from qgdp_jax.data import DataError
    path = expert_path(assets)
    if not os.path.exists(path):
        raise DataError(f"no AntMaze expert at {path} (train one with "
                        f"`python -m experiments.antmaze_expert train --out DIR`)")
    z = np.load(path)
    actor = {k[len("actor/"):]: z[k] for k in z.files if k.startswith("actor/")}
    import hashlib
    with open(path, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()
    return dict(path=path, sha256=digest, params=sac.params_from_numpy(actor),
                hidden=tuple(int(h) for h in z["hidden"]))


def make_controller(maze: str, hidden: tuple, deterministic: bool = False):
    """``act(params, obs, goal, key) -> action`` (jittable, vmappable over obs/goal/key): D4RL's
    BFS waypoint direction fed to the goal-reaching ant (``sac.Actor``); a tanh-Gaussian sample
    (D4RL collected with its SAC's exploration policy) unless ``deterministic``."""
    import jax
    from qgdp_jax.data import behaviour_sac as sac
    actor = sac.Actor(ACTION_DIM, tuple(hidden))

    def act(params, obs, goal, key):
        kw, ka = jax.random.split(key)
        direction = waypoint_direction(maze, obs[:2], goal, kw)
        x = policy_input(obs, direction)
        return sac.policy_apply(actor, params, x, None if deterministic else ka)

    return act


# ----------------------------------------------------------------------------- registry

SUCCESS_REFERENCE = ("success", 0.0, 1.0)   # D4RL's antmaze REF_MIN / REF_MAX: 100 x success
FINAL_EPISODES = 100    # the reported setting's success rate is over 100 evaluation episodes


def task_spec(task: str) -> TaskSpec:
    """The ``TaskSpec`` of an AntMaze task: backend ``"antmaze"`` (this module's env), 29 / 8
    dims, reward r - 1 and expectile 0.9 for IQL-style critics, 700 or 1000 steps, scored as
    100 x success (a return is 1 at the goal, where the episode ends, else 0), the selected
    pairs scored again on 100 fresh episodes."""
    t = get_task(task)
    return TaskSpec(t.name, t.name, t.name[len("antmaze-"):], OBS_DIM, ACTION_DIM,
                    backend="antmaze", reward_convention="antmaze", expectile=EXPECTILE,
                    episode_length=t.episode_length, reference="success",
                    references=(SUCCESS_REFERENCE,), final_episodes=FINAL_EPISODES)


for _name in TASKS:
    register_task(task_spec(_name))
