"""MJX's two implementations of the same physics, side by side: ``impl="jax"`` (what the envs
use) against ``impl="warp"`` (MuJoCo Warp, NVIDIA Warp kernels called from JAX), on the
Gymnasium-v5 MJCFs of ``gym_mjx`` and AntMaze's three mazes (raw ``mjx.step``, ``frame_skip``
steps per env step, no env wrapper: the port's collider swap is JAX-only).

    python -m experiments.bench_warp [--envs hopper walker2d halfcheetah ant antmaze-umaze ...]
        [--batch 700 7000] [--steps 200] [--parity-steps 300] [--parity-batch 8] [--json-out FILE]

Parity: ``--parity-batch`` worlds from the same perturbed initial states under the same
uniform-random actions, both implementations; the max |qpos difference| over worlds after every
env step (``qpos_gap``, its maximum ``max_qpos_gap``), beside the JAX rollout against itself
from states 1e-6 apart (``chaos_qpos_gap``: contacts amplify any float difference); and the
step's own disagreement: one env step of each implementation from every state of the JAX
rollout (``one_step_qpos_gap_*``; ``one_step_jax_refresh_gap_max`` is JAX's own step from a
fresh data, which drops the solver's warm start). A maze's worlds start 1 m from a wall
(``MAZE_START_XY``). ``one_step_vs_c``: each implementation's one step against C MuJoCo's
(float64, every contact pair) from the same states (a maze: apart for the steps in which C's
ant touches a wall, ``wall_contact_states`` of them), and that of MJX-JAX with C's
plane-capsule contact frames (``jax_c_frames``: what ``gym_mjx`` and AntMaze's envs step;
raw ``mjx.step`` of either implementation has MJX's; a maze adds ``jax_c_frames_all_pairs``,
the same without the ``max_geom_pairs`` filter).
Speed: ``jit(lax.scan)`` of ``--steps`` env steps over a ``vmap`` of each ``--batch`` worlds,
compile excluded, best of 3: env steps per second. Needs ``warp-lang`` and ``mujoco-warp``
(the registry has 1.19.0 and 4.0.0; not in the project's dependencies); without them
``--impls warp`` is refused in one line.
"""

from __future__ import annotations

import sys

from experiments.common import (ArgumentParser, UserError, at_least, cli_main, exit_status,
                                output_file, write_json)

IMPLS = ("jax", "warp")
LOCOMOTION = ("hopper", "walker2d", "halfcheetah", "ant")
# AntMaze's physics: the D4RL ant in each maze (antmaze.mj_model, walls and all; MJX-JAX's
# max_geom_pairs filter as the envs use it), 5 frames per env step
MAZES = ("antmaze-umaze", "antmaze-medium", "antmaze-large")
ENVS = LOCOMOTION + MAZES
# A maze's worlds start here, not at the origin (cell (1, 1)'s centre): 1 m from the face of the
# wall cell (0, 1) at y = -2, which the ant's legs (1.1 m reach) touch, so the parity rollouts
# exercise the ant-wall contacts (the origin is 2 m from every wall: no contact in 50 steps)
MAZE_START_XY = (0.0, -1.0)


def check_impls(impls) -> None:
    """UserError (one line) for an unknown implementation, or ``warp`` without its packages."""
    for impl in impls:
        if impl not in IMPLS:
            raise UserError(f"--impls: unknown implementation {impl!r}; expected jax or warp")
    if "warp" in impls:
        try:
            import mujoco_warp  # noqa: F401
            import warp  # noqa: F401
        except ImportError as e:
            raise UserError(f"--impls warp needs warp-lang and mujoco-warp ({e}); pip install "
                            "warp-lang==1.19.0 mujoco-warp==4.0.0") from None


def _model(env: str, all_pairs: bool = False):
    """(C model, frame skip); ``all_pairs``: a maze without its ``max_geom_pairs`` filter."""
    if env in MAZES:
        from qgdp_jax.envs import antmaze
        maze = env.removeprefix("antmaze-")
        return (antmaze.mj_model(maze, None) if all_pairs else antmaze.mj_model(maze),
                antmaze.FRAME_SKIP)
    from qgdp_jax.envs import gym_mjx
    return gym_mjx._mj_model(env), int(gym_mjx._DEFAULTS[env]["frame_skip"])


def start_qpos(env: str, m):
    """(nq,) float64: the rollouts' mean initial qpos, ``m.qpos0`` (a maze: torso at
    ``MAZE_START_XY``)."""
    import numpy as np
    q = np.array(m.qpos0, dtype=np.float64)
    if env in MAZES:
        q[:2] = MAZE_START_XY
    return q


def c_one_step(env: str, qpos, qvel, ctrl):
    """One env step of C MuJoCo (all contact pairs, float64) from each of the N states, each
    from a fresh data as ``make_one_step``'s: ((N, nq) next qpos, (N,) bool: the ant touched a
    wall (a contact, margin included, with a ``block_i_j`` box) at the start of any of the
    step's frames or at its end; None for an env without walls). RK4 models step by
    ``gym_mjx.classic_rk4_step`` (the RK4 MJX implements), the others by ``mj_step``."""
    import mujoco
    import numpy as np
    from qgdp_jax.envs.gym_mjx import classic_rk4_step
    m, frame_skip = _model(env)
    d = mujoco.MjData(m)
    rk4 = m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    if env in MAZES:
        from qgdp_jax.envs import antmaze
        walls = antmaze.wall_geom_ids(m)
    else:
        walls = frozenset()

    def at_wall() -> bool:
        mujoco.mj_forward(m, d)
        return any(int(c.geom[0]) in walls or int(c.geom[1]) in walls
                   for c in d.contact[:d.ncon])

    nxt, touched = [], []
    for q, v, a in zip(*(np.asarray(x, np.float64) for x in (qpos, qvel, ctrl))):
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:] = q, v
        hit = False
        for _ in range(frame_skip):
            hit = (bool(walls) and at_wall()) or hit
            if rk4:
                classic_rk4_step(m, d, a, 1)
            else:
                d.ctrl[:] = a
                mujoco.mj_step(m, d)
        touched.append((bool(walls) and at_wall()) or hit)
        nxt.append(d.qpos.copy())
    return np.asarray(nxt), (np.asarray(touched, bool) if env in MAZES else None)


def _data(m, impl: str, batch: int):
    from mujoco import mjx
    if impl == "warp":
        # Warp's contact buffer is one for all worlds (vmap's batch): its per-world default
        # times the batch, else contacts overflow and are dropped
        from mujoco_warp._src.io import _default_nconmax
        return mjx.make_data(m, impl=impl, naconmax=batch * _default_nconmax(m))
    return mjx.make_data(m, impl=impl)


def make_one_step(env: str, impl: str, batch: int, all_pairs: bool = False):
    """jitted ``step(qpos, qvel, ctrl) -> qpos`` after one env step from each of ``batch``
    given states (a fresh data with that qpos, qvel and ctrl: what the step reads);
    ``all_pairs``: a maze's model without its ``max_geom_pairs`` filter."""
    import jax
    from mujoco import mjx

    m, frame_skip = _model(env, all_pairs)
    mx = mjx.put_model(m, impl=impl)
    d0 = _data(m, impl, batch)

    def one(q, v, a):
        d = d0.replace(qpos=q.astype(d0.qpos.dtype), qvel=v.astype(d0.qvel.dtype),
                       ctrl=a.astype(d0.qpos.dtype))
        return jax.lax.fori_loop(0, frame_skip, lambda _, dd: mjx.step(mx, dd), d).qpos

    return jax.jit(jax.vmap(one))


def make_rollout(env: str, impl: str, batch: int, steps: int, nudge: float = 0.0,
                 with_states: bool = False):
    """jitted ``run(key) -> qpos`` of shape (steps, batch, nq): ``batch`` worlds from
    ``start_qpos`` + 0.005 N(0, 1) (+ ``nudge`` N(0, 1) more, another draw), ``steps`` env steps
    of uniform actions in [-1, 1], all from ``key``, so two implementations given one key step
    the same worlds under the same actions. ``with_states``: (qpos, qvel, action, next qpos)
    per step."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    m, frame_skip = _model(env)
    mx = mjx.put_model(m, impl=impl)
    d0 = _data(m, impl, batch)
    qpos0 = jnp.asarray(start_qpos(env, m), d0.qpos.dtype)

    def start(k):
        k, kn = jax.random.split(k)
        q = qpos0 + 0.005 * jax.random.normal(k, qpos0.shape, qpos0.dtype)
        q = q + nudge * jax.random.normal(kn, qpos0.shape, qpos0.dtype)
        return mjx.forward(mx, d0.replace(qpos=q))

    def env_step(d, a):
        d = d.replace(ctrl=a.astype(d.qpos.dtype))
        return jax.lax.fori_loop(0, frame_skip, lambda _, dd: mjx.step(mx, dd), d)

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        d = jax.vmap(start)(jax.random.split(k0, batch))
        acts = jax.random.uniform(k1, (steps, batch, m.nu), minval=-1.0, maxval=1.0)

        def body(d, a):
            d2 = jax.vmap(env_step)(d, a)
            return d2, ((d.qpos, d.qvel, a, d2.qpos) if with_states else d2.qpos)

        return jax.lax.scan(body, d, acts)[1]

    return run


JAX_C_FRAMES = "jax_c_frames"   # one_step_vs_c's third entry: the envs' own MJX-JAX step
JAX_C_FRAMES_ALL_PAIRS = "jax_c_frames_all_pairs"   # a maze's fourth: that, unfiltered
NUDGE = 1e-6   # the chaos reference: the JAX rollout against itself from states this far off


def _first_above(gap, tol=1e-3):
    import numpy as np
    return int(np.argmax(gap > tol)) + 1 if (gap > tol).any() else None


def parity(env: str, batch: int, steps: int, seed: int = 0) -> dict:
    """Both implementations from the same states and actions: the max |qpos gap| over worlds
    after each env step; beside it the chaos reference, the JAX rollout against itself from
    initial states ``NUDGE`` apart (contacts amplify any float difference, so a gap that grows
    like this one is float rounding, not another physics)."""
    import jax
    import numpy as np
    key = jax.random.PRNGKey(seed)
    q = {impl: np.asarray(make_rollout(env, impl, batch, steps)(key), np.float64)
         for impl in IMPLS}
    nudged = np.asarray(make_rollout(env, "jax", batch, steps, NUDGE)(key), np.float64)
    gap = np.abs(q["jax"] - q["warp"]).max(axis=(1, 2))
    chaos = np.abs(q["jax"] - nudged).max(axis=(1, 2))
    # one step from each state of the JAX rollout, in both: the step's own disagreement
    qs, vs, acts, nxt = (np.asarray(x) for x in make_rollout(
        env, "jax", batch, steps, with_states=True)(key))
    flat = [x.reshape((steps * batch,) + x.shape[2:]) for x in (qs, vs, acts)]
    one = {impl: np.asarray(make_one_step(env, impl, steps * batch)(*flat), np.float64)
           for impl in IMPLS}
    step_gap = {impl: np.abs(one[impl] - nxt.reshape(steps * batch, -1)).max(axis=1)
                .reshape(steps, batch) for impl in IMPLS}
    # and MJX-JAX with MuJoCo C's plane-capsule contact frames, as gym_mjx's and AntMaze's envs
    # step (the frames are JAX-only: traced while gym_mjx swaps them in)
    from qgdp_jax.envs.gym_mjx import c_plane_capsule_frames
    with c_plane_capsule_frames():
        one[JAX_C_FRAMES] = np.asarray(make_one_step(env, "jax", steps * batch)(*flat),
                                       np.float64)
        if env in MAZES:   # and without the max_geom_pairs filter: what the filter costs
            one[JAX_C_FRAMES_ALL_PAIRS] = np.asarray(make_one_step(
                env, "jax", steps * batch, all_pairs=True)(*flat), np.float64)
    # the same steps in C MuJoCo (float64, all pairs): which implementation is nearer to it,
    # in a maze apart for the states that touch a wall
    c_next, wall = c_one_step(env, *flat)
    c_gap = {impl: np.abs(x - c_next).max(axis=1) for impl, x in one.items()}

    def summary(g):
        out = dict(max=float(g.max()), median=float(np.median(g)))
        if wall is not None:
            out.update(max_touching_wall=float(g[wall].max()) if wall.any() else None,
                       max_elsewhere=float(g[~wall].max()) if (~wall).any() else None)
        return out

    return dict(env=env, batch=batch, steps=steps,
                wall_contact_states=None if wall is None else int(wall.sum()),
                one_step_vs_c={impl: summary(g) for impl, g in c_gap.items()},
                one_step_qpos_gap_max=float(step_gap["warp"].max()),
                one_step_qpos_gap_median=float(np.median(step_gap["warp"])),
                one_step_jax_refresh_gap_max=float(step_gap["jax"].max()),
                max_qpos_gap=float(gap.max()),
                qpos_gap=[float(x) for x in gap], first_step_above_1e_3=_first_above(gap),
                nudge=NUDGE, chaos_qpos_gap=[float(x) for x in chaos],
                chaos_first_step_above_1e_3=_first_above(chaos))


def speed(env: str, impl: str, batch: int, steps: int, repeats: int = 3) -> dict:
    from experiments.bench_physics import time_keyed
    return dict(env=env, impl=impl, batch=batch, steps=steps,
                **time_keyed(make_rollout(env, impl, batch, steps), batch * steps, repeats))


@cli_main
def main(argv=None) -> int:
    p = ArgumentParser(prog="python -m experiments.bench_warp",
                       description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=list(LOCOMOTION), choices=ENVS,
                   help="default: the locomotion four; antmaze-{umaze,medium,large} too")
    p.add_argument("--impls", nargs="+", default=list(IMPLS), help="jax and/or warp")
    p.add_argument("--batch", type=int, nargs="+", default=[700, 7000])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--parity-steps", type=int, default=300, help="0: no parity rollout")
    p.add_argument("--parity-batch", type=int, default=8)
    p.add_argument("--json-out")
    a = p.parse_args(argv)
    check_impls(a.impls)
    at_least(min(a.batch), 1, "--batch")
    at_least(a.steps, 1, "--steps")
    at_least(a.parity_steps, 0, "--parity-steps")
    at_least(a.parity_batch, 1, "--parity-batch")
    if a.parity_steps and set(a.impls) != set(IMPLS):
        raise UserError("--parity-steps compares both implementations: give --impls jax warp "
                        "or --parity-steps 0")
    if a.json_out:
        output_file(a.json_out, "--json-out")
    import jax
    d = jax.devices()[0]
    record = {"device": f"{d} ({d.device_kind})", "parity": [], "speed": []}

    def save():
        if a.json_out:
            write_json(a.json_out, record, indent=1)

    for env in a.envs:
        if a.parity_steps:
            record["parity"].append(parity(env, a.parity_batch, a.parity_steps))
            r = record["parity"][-1]
            print(f"{env}: one env step from the same state: max |qpos gap| "
                  f"{r['one_step_qpos_gap_max']:.3g} (median {r['one_step_qpos_gap_median']:.3g};"
                  f" JAX from a fresh data: {r['one_step_jax_refresh_gap_max']:.3g})", flush=True)
            print(f"{env}: max |qpos gap| {r['max_qpos_gap']:.3g} over {a.parity_steps} steps "
                  f"x {a.parity_batch} worlds, first step above 1e-3: "
                  f"{r['first_step_above_1e_3']} (JAX against itself {NUDGE:g} apart: "
                  f"{r['chaos_first_step_above_1e_3']})", flush=True)
            if r["wall_contact_states"] is not None:
                print(f"{env}: {r['wall_contact_states']} of {a.parity_steps * a.parity_batch} "
                      "one-step states touch a wall within the step (C MuJoCo)", flush=True)
            for impl, g in r["one_step_vs_c"].items():
                print(f"{env}: one env step against C MuJoCo, {impl}: max |qpos gap| "
                      + ", ".join(f"{k} {v:.3g}" for k, v in g.items() if v is not None),
                      flush=True)
            save()
        for b in a.batch:
            for impl in a.impls:
                record["speed"].append(speed(env, impl, b, a.steps))
                r = record["speed"][-1]
                print(f"{env} {impl} batch {b}: {r['env_steps_per_s']:.0f} env-steps/s "
                      f"(compile + first {r['compile_and_first_s']:.1f} s)", flush=True)
                save()
    return 0


if __name__ == "__main__":
    sys.exit(exit_status(main()))
