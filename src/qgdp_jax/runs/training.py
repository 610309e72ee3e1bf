"""The training driver behind ``make train``: seeds in one compiled program (vmapped, or folded
into the networks' member axis with ``QGDPConfig.seed_batching="fold"``), phases run
in jitted dispatches of ``steps_per_dispatch`` steps, orbax checkpoints at a fixed interval,
exact resume, NaN detection, metrics as JSONL.

Determinism: the key of dispatch c of phase p for seed i is agent.dispatch_key(key_i, p, c) (the
schedule of ``make_train`` too, so this driver and ``jax.vmap(train)`` agree), and
the labels are recomputed from the frozen critic, so a run resumed from any checkpoint ends
with the same state and metrics as one that was never interrupted (same machine, same jax).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from typing import Callable, NamedTuple

import jax
import numpy as np

from qgdp_jax.runs import checkpoint as ckpt
from qgdp_jax.agent import AgentState, dispatch_key, make_agent, seed_scans
from qgdp_jax.config import QGDPConfig
from qgdp_jax.data import Dataset
from qgdp_jax.util.devices import batch_mesh, replicate, shard_leading
from qgdp_jax.evaluation import PAPER_GUIDANCE, PAPER_Q, SMALL_GUIDANCE, SMALL_Q
from qgdp_jax.util.files import atomic_open

PHASES = ("critic", "actor")


class TrainingError(RuntimeError):
    """Training cannot go on (e.g. a non-finite loss); the last good checkpoint is kept."""


@dataclasses.dataclass(frozen=True)
class Profile:
    """A named set of config overrides plus evaluation settings."""

    name: str
    config: dict
    checkpoint_every: int  # dispatches between checkpoints
    eval_q: tuple
    eval_guidance: tuple
    eval_episodes: int
    eval_steps: int
    description: str
    final_episodes: int | None = None  # cap on the task's re-scoring episodes (None: the task's)



PROFILES = {
    # The critic pass and Mish backward are not hyperparameters (the same updates either way);
    # split + recompute ran the 3-seed critic step in 0.694 ms against packed + autodiff's
    # 0.982 ms on an H200 (docs/results/bench.md). Each run's config.json says which it used.
    # Seeds stay vmapped: seed_batching="fold" compiles to the same GPU program and time
    # (docs/results/bench.md, H100), and vmap keeps the recorded runs' updates bit for bit.
    "paper": Profile("paper", dict(critic_pass="split", mish_backward="recompute"), 50,
                     PAPER_Q, PAPER_GUIDANCE, 10, 1000,
                     "Table 5: batch 2560, 4e5 critic + 4e5 actor steps; 10 q x 7 lambda grid, "
                     "10 episodes of 1000 steps"),
    "cpu": Profile("cpu", dict(batch_size=256, critic_steps=6000, actor_steps=6000,
                               steps_per_dispatch=500), 4,
                   SMALL_Q, SMALL_GUIDANCE, 2, 1000,
                   "reduced CPU default: batch 256, 6000 + 6000 steps; Table 3 small grid "
                   "(7 q x 2 lambda), 2 episodes of 1000 steps"),
    "tiny": Profile("tiny", dict(batch_size=64, critic_steps=40, actor_steps=40,
                                 steps_per_dispatch=10, hidden_dim=32), 2,
                    (0.5, 1.0), (0.3, 1.0), 2, 20, "smoke test: seconds on CPU",
                    final_episodes=3),
}


def eval_steps(profile: Profile, task) -> int:
    """Env steps per evaluation episode: the profile's, at most the task's episode length
    (AntMaze's umaze ends at 700)."""
    from qgdp_jax.envs import get_task
    return min(int(profile.eval_steps), int(get_task(task).episode_length))


def final_episodes(profile: Profile, task) -> int:
    """Fresh episodes per seed for the selected pairs after the grid: the task's (AntMaze 100,
    locomotion 0), at most the profile's cap."""
    from qgdp_jax.envs import get_task
    n = int(get_task(task).final_episodes)
    return n if profile.final_episodes is None else min(n, int(profile.final_episodes))


def get_profile(name: str) -> Profile:
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}; expected one of {sorted(PROFILES)}")
    return PROFILES[name]


# checkpoints from before the data was recorded: generated data then meant recipe v1
_LEGACY_DATA = {"brax": "generated-v1"}


def check_resumable(checkpoint_dir: str, cfg, num_seeds: int, seed: int,
                    data: str | None = None) -> int | None:
    """The newest checkpoint step in ``checkpoint_dir`` (None if none), after checking that it was
    made by the same algorithm, config, number of seeds and seed, and on the same ``data``
    (``experiments.train.data_source_id``, e.g. ``generated-v2``; None: not checked); else
    TrainingError (nothing is touched). ``cfg``: a QGDPConfig or a baseline's config
    (``qgdp_jax.agents``)."""
    done = ckpt.latest_step(checkpoint_dir) if os.path.isdir(checkpoint_dir) else None
    if done is None:
        return None
    meta = ckpt.read_meta(checkpoint_dir, done)
    algo = getattr(cfg, "algo", "qgdp")
    if meta.get("algo", "qgdp") != algo:
        raise TrainingError(f"checkpoint in {checkpoint_dir} was made by "
                            f"{meta.get('algo', 'qgdp')}, not {algo}; use another --run-dir")
    saved = type(cfg).from_dict(meta["config"]).to_dict()
    differ = [f"{k} {saved[k]!r} there, {v!r} now" for k, v in cfg.to_dict().items()
              if saved[k] != v]
    if meta.get("num_seeds") != num_seeds:
        differ.append(f"seeds {meta.get('num_seeds')!r} there, {num_seeds!r} now")
    if meta["extra"].get("seed") != seed:
        differ.append(f"seed {meta['extra'].get('seed')!r} there, {seed!r} now")
    there = meta["extra"].get("data", _LEGACY_DATA.get(meta["extra"].get("backend")))
    if data is not None and there is not None and there != data:
        differ.append(f"data {there} there, {data} now")
    if differ:  # e.g. a run begun under another profile's config
        raise TrainingError(
            f"checkpoint in {checkpoint_dir} was made with another config/seeds "
            f"({'; '.join(differ)}); use another --run-dir, delete it, or --override the "
            "config back")
    return done


def phase_chunks(cfg: QGDPConfig) -> list[tuple[str, int, int]]:
    """[(phase, chunk_index_in_phase, num_steps)] for the whole run, in order."""
    out = []
    for phase, total in (("critic", cfg.critic_steps), ("actor", cfg.actor_steps)):
        n = math.ceil(total / cfg.steps_per_dispatch)
        for c in range(n):
            out.append((phase, c, min(cfg.steps_per_dispatch, total - c * cfg.steps_per_dispatch)))
    return out


def chunk_keys(seed_keys: jax.Array, phase: str, chunk: int) -> jax.Array:
    """(num_seeds,) keys for dispatch ``chunk`` of ``phase`` (``agent.dispatch_key`` per seed)."""
    p = PHASES.index(phase)
    return jax.vmap(lambda k: dispatch_key(k, p, chunk))(seed_keys)


def short_floats(x):
    """A float32 array (or scalar) as Python floats written with the fewest digits that read
    back to the same float32: ~9 characters a value in metrics.jsonl instead of float64's ~18,
    nothing lost. Other dtypes: ``tolist()`` as is."""
    a = np.asarray(x)
    if a.dtype != np.float32:
        return a.tolist()
    out = [float(str(v)) for v in a.reshape(-1)]  # numpy's str: shortest unique float32 digits
    return out[0] if a.ndim == 0 else np.asarray(out, dtype=object).reshape(a.shape).tolist()


@dataclasses.dataclass
class RunResult:
    state: AgentState
    metrics_rows: list
    phase_seconds: dict
    steps_per_second: dict
    resumed_from: int | None


class PhaseFns(NamedTuple):
    """The jitted phase functions of one (config, dims), over a leading seed axis."""
    init: Callable      # (S,) keys -> AgentState with a leading seed axis
    critic: Callable    # (state, dataset, (S,) keys, num_steps) -> (state, metrics)
    actor: Callable     # (state, dataset, counts, (S,) keys, num_steps) -> (state, metrics)
    labels: Callable    # (state, dataset) -> counts


@functools.lru_cache(maxsize=8)
def phase_fns(cfg: QGDPConfig, obs_dim: int, action_dim: int) -> PhaseFns:
    """Cached per (config, dims): jit keys its compiled programs on the function object, so a
    second run of the same config in one process (another seed run of a suite, a rerun, a
    resume) reuses the first run's compiles instead of recompiling identical programs."""
    agent = make_agent(cfg, obs_dim, action_dim)
    critic_scan, actor_scan = seed_scans(agent)  # cfg.seed_batching: vmapped or folded seeds
    return PhaseFns(
        jax.jit(jax.vmap(agent.init)),
        jax.jit(critic_scan, static_argnums=3),
        jax.jit(actor_scan, static_argnums=4),
        jax.jit(jax.vmap(agent.label_counts, in_axes=(0, None))))


def train_seeds(cfg: QGDPConfig, dataset: Dataset, *, num_seeds: int, seed: int,
                checkpoint_dir: str, checkpoint_every: int, metrics_path: str,
                extra_meta: dict | None = None, progress: bool = True,
                stop_after: int | None = None) -> RunResult:
    """Train ``num_seeds`` agents together (one program, ``cfg.seed_batching``), resuming from
    ``checkpoint_dir`` if it holds a checkpoint. ``stop_after`` ends after that many dispatches
    in total (for tests of resume).

    The seed axis is sharded over ``jax.devices()`` when it divides evenly; the dataset is
    replicated.
    """
    fns = phase_fns(cfg, dataset.obs_dim, dataset.action_dim)
    n_dev = len(jax.devices())
    mesh = batch_mesh() if n_dev > 1 and num_seeds % n_dev == 0 else None
    seed_keys = jax.random.split(jax.random.key(seed), num_seeds)
    if mesh is not None:
        dataset = replicate(dataset, mesh)

    critic_fn, actor_fn, label_fn = fns.critic, fns.actor, fns.labels

    chunks = phase_chunks(cfg)
    done = check_resumable(checkpoint_dir, cfg, num_seeds, seed)
    if done is not None:
        state, _, _ = ckpt.restore(checkpoint_dir, done)
    else:
        state = fns.init(seed_keys)
    if mesh is not None:
        state = shard_leading(state, mesh)
    else:
        # orbax restores arrays committed to the device and jit keys its programs on that, so a
        # fresh state is committed too: a resumed run reuses the programs of a fresh one in the
        # same process (and vice versa) instead of compiling them again
        state = jax.device_put(state, jax.devices()[0])
    start = done or 0
    rows = _read_rows(metrics_path, start)
    _write_rows(metrics_path, rows)

    meta_extra = dict(extra_meta or {}, seed=seed)
    counts = None

    def save(n_done: int, st) -> None:
        ckpt.save(checkpoint_dir, n_done, st, cfg, obs_dim=dataset.obs_dim,
                  action_dim=dataset.action_dim, num_seeds=num_seeds,
                  extra=dict(meta_extra, phase=chunks[n_done - 1][0], chunk=n_done))

    def dispatch(phase, c, n, st):
        nonlocal counts
        keys = chunk_keys(seed_keys, phase, c)
        if phase == "critic":
            return critic_fn(st, dataset, keys, n)
        if counts is None:
            counts = label_fn(st, dataset)  # frozen critic: labels computed once
        return actor_fn(st, dataset, counts, keys, n)

    state, seconds, steps_done = _drive(
        chunks, start, state, dispatch, save, rows=rows, checkpoint_dir=checkpoint_dir,
        metrics_path=metrics_path, checkpoint_every=checkpoint_every,
        steps_per_dispatch=cfg.steps_per_dispatch, progress=progress, stop_after=stop_after,
        label=lambda phase: f"{phase} phase", where=lambda phase: f"the {phase} phase")
    seconds = {p: seconds.get(p, 0.0) for p in PHASES}
    sps = {p: (steps_done.get(p, 0) / seconds[p] if seconds[p] > 0 else None) for p in PHASES}
    return RunResult(state, rows, seconds, sps, done)


def _drive(chunks, start: int, state, dispatch: Callable, save: Callable, *, rows: list,
           checkpoint_dir: str, metrics_path: str, checkpoint_every: int,
           steps_per_dispatch: int, progress: bool, stop_after: int | None,
           label: Callable, where: Callable):
    """The dispatch loop of ``train_seeds`` and ``train_baseline_seeds``: runs ``chunks[start:]``
    ((phase, chunk, steps) each) through ``dispatch(phase, chunk, steps, state) -> (state,
    metrics)``, records a metrics row per dispatch (its wall time, device, per-seed values),
    stops on a non-finite metric, calls ``save(dispatches_done, state)`` every ``checkpoint_every``
    dispatches and at the end of each phase, one progress bar per phase (``label(phase)``).
    On Ctrl-C it saves the newest recorded state first. Returns (state, seconds per phase,
    steps per phase)."""
    from tqdm.auto import tqdm

    totals, seconds, steps_done = {}, {}, {}
    for ph, _, n in chunks:
        totals[ph] = totals.get(ph, 0) + n
        seconds[ph], steps_done[ph] = 0.0, 0
    bars = {}
    # the newest state whose metrics are recorded, and its dispatch count: what Ctrl-C saves
    recorded, recorded_g = state, start
    t_mark = time.perf_counter()  # when the previous dispatch was recorded (or the phase began)
    device = device_label()   # in every row: a run resumed on another card names both

    def finish(g: int, st, m) -> None:
        """Wait for dispatch ``g``'s metrics, check and record them, checkpoint if due."""
        nonlocal recorded, recorded_g, t_mark
        phase, c, n = chunks[g]
        m = jax.device_get(m)
        now = time.perf_counter()
        dt, t_mark = now - t_mark, now
        seconds[phase] += dt
        steps_done[phase] += n
        bad = [k for k, v in m.items() if not np.all(np.isfinite(v))]  # host-side: no device ops
        if bad:
            last = ckpt.latest_step(checkpoint_dir)
            raise TrainingError(
                f"non-finite {', '.join(bad)} in {where(phase)} at dispatch {c} "
                f"(step {c * steps_per_dispatch + n}); last good checkpoint: "
                f"{'none' if last is None else os.path.join(checkpoint_dir, str(last))}")
        # seconds: this dispatch's wall time (with its compile, if first in the process), so
        # the rows of a run resumed across processes still sum to its whole training time
        row = {"phase": phase, "chunk": g, "phase_step": c * steps_per_dispatch + n,
               "seconds": dt, "device": device,
               **{k: short_floats(np.mean(v)) for k, v in m.items()},
               "per_seed": {k: short_floats(v) for k, v in m.items()}}
        rows.append(row)
        _append_row(metrics_path, row)
        bars[phase].update(n)
        bars[phase].set_postfix({k: f"{row[k]:.3g}" for k in m if k.endswith("loss")})
        last_of_phase = g + 1 == len(chunks) or chunks[g + 1][0] != phase
        recorded, recorded_g = st, g + 1
        if (g + 1) % checkpoint_every == 0 or last_of_phase:
            save(g + 1, st)

    # One dispatch stays queued ahead: dispatch g + 1 is launched (asynchronously, on g's
    # future state) before g's metrics are read, so the device does not wait for the host's
    # recording and checkpointing. Not across a phase boundary: each phase's time then holds
    # its own compile. The updates are the same either way.
    pending = None  # (g, state after dispatch g, its metrics, not yet read)
    try:
        for g in range(start, len(chunks)):
            if stop_after is not None and g >= stop_after:
                break
            phase, c, n = chunks[g]
            if pending is not None and chunks[pending[0]][0] != phase:
                finish(*pending)
                pending = None
            if phase not in bars:
                for b in bars.values():
                    b.close()
                before = sum(m for ph, _, m in chunks[:g] if ph == phase)
                bars[phase] = tqdm(total=totals[phase], initial=before, desc=label(phase),
                                   unit="step", unit_scale=True, disable=not progress,
                                   dynamic_ncols=True)
            if pending is None:
                t_mark = time.perf_counter()
            state, m = dispatch(phase, c, n, state)
            if pending is not None:
                finish(*pending)
            pending = (g, state, m)
        if pending is not None:
            finish(*pending)
    except KeyboardInterrupt:
        # checkpoint what is recorded (not the dispatch in flight), so a rerun loses nothing
        if recorded_g > start and ckpt.latest_step(checkpoint_dir) != recorded_g:
            save(recorded_g, recorded)
        raise
    finally:
        for b in bars.values():
            b.close()
    return state, seconds, steps_done


# ----------------------------------------------------------------------------- baselines

BASELINE_PHASE = "train"


@functools.lru_cache(maxsize=8)
def baseline_fns(cfg, obs_dim: int, action_dim: int):
    """(init (S,) keys, dataset -> state; scan (state, dataset, (S,) keys, n) -> (state, metrics))
    of a baseline, jitted and seed-vmapped; cached per (config, dims) as ``phase_fns``."""
    from qgdp_jax import agents
    agent = agents.make_baseline(cfg, obs_dim, action_dim)
    return (jax.jit(jax.vmap(agent.init, in_axes=(0, None))),
            jax.jit(jax.vmap(agent.train_scan, in_axes=(0, None, 0, None)), static_argnums=3))


def baseline_chunks(cfg) -> list[tuple[str, int, int]]:
    """[("train", chunk, num_steps)] of a baseline's one phase."""
    n = math.ceil(cfg.num_steps / cfg.steps_per_dispatch)
    return [(BASELINE_PHASE, c, min(cfg.steps_per_dispatch,
                                    cfg.num_steps - c * cfg.steps_per_dispatch))
            for c in range(n)]


def train_baseline_seeds(cfg, dataset: Dataset, *, num_seeds: int, seed: int, checkpoint_dir: str,
                         checkpoint_every: int, metrics_path: str, extra_meta: dict | None = None,
                         progress: bool = True, stop_after: int | None = None,
                         prepare: Callable | None = None) -> RunResult:
    """``train_seeds`` for a baseline (``qgdp_jax.agents``): one phase of ``cfg.num_steps``
    steps in dispatches of ``cfg.steps_per_dispatch``, the seeds vmapped, the same checkpoint
    layout (meta gains ``algo``), exact resume, NaN stop and metrics.jsonl rows (phase
    "train"). Dispatch c of seed i is keyed by ``dispatch_key(key_i, 0, c)``, as
    ``agents.make_train``. ``prepare(state) -> state`` runs on a fresh (not a restored) state:
    IQL-AWR puts qGDP's trained critic in there."""
    from qgdp_jax.agents.common import TRAIN_PHASE

    init_fn, scan_fn = baseline_fns(cfg, dataset.obs_dim, dataset.action_dim)
    n_dev = len(jax.devices())
    mesh = batch_mesh() if n_dev > 1 and num_seeds % n_dev == 0 else None
    seed_keys = jax.random.split(jax.random.key(seed), num_seeds)
    if mesh is not None:
        dataset = replicate(dataset, mesh)
    chunks = baseline_chunks(cfg)
    done = check_resumable(checkpoint_dir, cfg, num_seeds, seed)
    if done is not None:
        state, _, _ = ckpt.restore(checkpoint_dir, done)
    else:
        state = init_fn(seed_keys, dataset)
        if prepare is not None:
            state = prepare(state)
    if mesh is not None:
        state = shard_leading(state, mesh)
    start = done or 0
    rows = _read_rows(metrics_path, start)
    _write_rows(metrics_path, rows)
    meta_extra = dict(extra_meta or {}, seed=seed)

    def save(n_done: int, st) -> None:
        ckpt.save(checkpoint_dir, n_done, st, cfg, obs_dim=dataset.obs_dim,
                  action_dim=dataset.action_dim, num_seeds=num_seeds,
                  extra=dict(meta_extra, phase=BASELINE_PHASE, chunk=n_done))

    def dispatch(phase, c, n, st):
        keys = jax.vmap(lambda k: dispatch_key(k, TRAIN_PHASE, c))(seed_keys)
        return scan_fn(st, dataset, keys, n)

    state, seconds, steps_done = _drive(
        chunks, start, state, dispatch, save, rows=rows, checkpoint_dir=checkpoint_dir,
        metrics_path=metrics_path, checkpoint_every=checkpoint_every,
        steps_per_dispatch=cfg.steps_per_dispatch, progress=progress, stop_after=stop_after,
        label=lambda phase: f"{cfg.algo} training", where=lambda phase: f"{cfg.algo} training")
    seconds, steps_done = seconds[BASELINE_PHASE], steps_done[BASELINE_PHASE]
    sps = {BASELINE_PHASE: steps_done / seconds if seconds > 0 else None}
    return RunResult(state, rows, {BASELINE_PHASE: seconds}, sps, done)


def device_label() -> str:
    """The devices this process computes on, e.g. ``1x NVIDIA H100 80GB HBM3`` or ``1x cpu``."""
    d = jax.devices()[0]
    return f"{len(jax.devices())}x {d.device_kind}"


def train_devices(rows: list, resumed_from: int | None = None) -> str | None:
    """The devices a run's dispatches ran on (metrics rows' ``device``), distinct ones in order
    of first use and joined by ", " (a run resumed on another card names both). Rows from
    before that field: this process's device if it ran the whole training (``resumed_from``
    None), else None (unknown)."""
    if rows and all("device" in r for r in rows):
        return ", ".join(dict.fromkeys(r["device"] for r in rows))
    return device_label() if resumed_from is None else None


def dispatch_seconds(rows: list) -> dict | None:
    """Per phase, the summed wall time of its dispatches (rows' ``seconds``), over every process
    a resumed run ran in; None when a row predates that field."""
    if not rows or any("seconds" not in r for r in rows):
        return None
    out = {}
    for r in rows:
        out[r["phase"]] = out.get(r["phase"], 0.0) + r["seconds"]
    return out


def _read_rows(path: str, upto_chunk: int) -> list:
    """Metric rows of dispatches already covered by the checkpoint (later ones are redone)."""
    if not os.path.exists(path):
        return []
    rows = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                break  # a line cut by kill -9
            if r["chunk"] < upto_chunk:
                rows.append(r)
    return rows


def _write_rows(path: str, rows: list) -> None:
    with atomic_open(path) as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")


def _append_row(path: str, row: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


def plot_losses(rows: list, path: str) -> None:
    """Loss curves (critic and actor phase) vs step, one PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, phase, keys in ((axes[0], "critic", ("q_loss", "v_loss", "quantile_loss")),
                            (axes[1], "actor", ("diffusion_loss",))):
        pr = [r for r in rows if r["phase"] == phase]
        for k in keys:
            if pr and k in pr[0]:
                ax.plot([r["phase_step"] for r in pr], [r[k] for r in pr], label=k)
        ax.set_title(f"{phase} phase")
        ax.set_xlabel("gradient step")
        ax.set_yscale("log")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
