"""Task registry: a task name is parsed once into a frozen ``TaskSpec`` that holds every fact
about the task; data, training and evaluation code take the spec.

    spec = get_task("hopper-medium-replay")             # brax's MJX env, generated MJX-D4RL data
    spec = get_task("hopper-medium-replay-v2", "gym")   # Gymnasium-v5 port, D4RL/Minari data
    spec.obs_dim, spec.action_dim, spec.episode_length, spec.expectile, spec.reward_convention
    spec.normalized_score(returns)                      # 100 * (R - random) / (expert - random)

A spec is keyed by (name, backend): the backend is the env family a policy is scored in, and
dims can differ between them (ant: 27 observations in brax, 105 in Gymnasium v5, which appends
``cfrc_ext``). The first backend registered for a name is its default, the one ``ALL_TASKS``
maps the name to. ``register_task`` adds a spec (AntMaze tasks are new entries).

Reference scores: ``"mjx"`` are random/expert returns measured in brax's MJX envs
(``assets/reference_scores.json``; not comparable with D4RL's returns), ``"mjx_v2"`` the same
measured in ``gym_mjx`` for the v2 datasets, ``"d4rl"`` are D4RL's
REF_MIN_SCORE/REF_MAX_SCORE, for Gymnasium-MuJoCo returns, ``"success"`` is AntMaze's (0 and 1:
100 x success rate). ``spec.reference`` is the default. AntMaze's six tasks register themselves
from ``envs.antmaze`` (backend ``"antmaze"``: its MJX env with D4RL's ant).
"""

from __future__ import annotations

import dataclasses
import json
import re
from importlib import resources

import numpy as np

ENVS = ("hopper", "walker2d", "halfcheetah", "ant")
KINDS = ("random", "medium", "medium-replay", "medium-expert", "expert")
TASKS = tuple(f"{e}-{k}" for e in ENVS for k in KINDS)  # generated data folds in the index
EPISODE_LENGTH = 1000
BACKENDS = ("brax", "gym", "antmaze")
REFERENCES = ("mjx", "mjx_v2", "d4rl", "success")

# (obs_dim, action_dim) per backend, measured once (brax 0.14.2 backend="mjx" with default env
# kwargs; the Gymnasium-v5 port): reading ``env.observation_size`` runs an eager reset, so it is
# not done at import.
_DIMS = {
    "brax": {"hopper": (11, 3), "walker2d": (17, 6), "halfcheetah": (17, 6), "ant": (27, 8)},
    "gym": {"hopper": (11, 3), "walker2d": (17, 6), "halfcheetah": (17, 6), "ant": (105, 8)},
}
_DEFAULT_REFERENCE = {"brax": "mjx", "gym": "d4rl", "antmaze": "success"}


class EnvError(ValueError):
    """Unknown environment or task name (one-line message)."""


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """One task on one backend.

    name: canonical task name (``"hopper-medium-replay"``, no ``-v2``); env: environment name
    (an AntMaze task's own name: its env is the maze with its goal); kind: dataset kind;
    obs_dim, action_dim: the backend env's dims; backend: ``"brax"``, ``"gym"`` or
    ``"antmaze"``; reward_convention: ``data.normalize_rewards``'s (``"locomotion"`` or
    ``"antmaze"``); expectile: IQL's tau (0.7 locomotion, 0.9 antmaze); episode_length: env
    steps before a time-limit cut (AntMaze: 700 umaze, 1000 the others); reference: the
    default references; references: ``((reference, random, expert), ...)``; final_episodes:
    fresh episodes per seed on which the selected pairs are scored again after the grid (0:
    none; AntMaze: 100, D4RL's protocol for the reported setting)."""

    name: str
    env: str
    kind: str
    obs_dim: int
    action_dim: int
    backend: str = "brax"
    reward_convention: str = "locomotion"
    expectile: float = 0.7
    episode_length: int = EPISODE_LENGTH
    reference: str = "mjx"
    references: tuple = ()
    final_episodes: int = 0

    def __str__(self) -> str:
        return self.name

    def reference_scores(self, reference: str | None = None) -> tuple[float, float]:
        """(random, expert) mean episode returns of ``reference`` (default ``self.reference``)."""
        reference = reference or self.reference
        if reference not in REFERENCES:
            raise EnvError(f"unknown reference {reference!r} ({'|'.join(REFERENCES)})")
        for ref, lo, hi in self.references:
            if ref == reference:
                return lo, hi
        if reference != "d4rl":
            which = "MJX" if reference == "mjx" else reference
            raise EnvError(f"no {which} reference scores for {self.env!r} yet in "
                           f"qgdp_jax/assets/reference_scores.json")
        raise EnvError(f"no {reference} reference scores for {self.env!r}")

    def normalized_score(self, returns, reference: str | None = None):
        """100 * (R - random) / (expert - random); float for a scalar, ndarray otherwise."""
        lo, hi = self.reference_scores(reference)
        r = np.asarray(returns, dtype=np.float64)
        out = 100.0 * (r - lo) / (hi - lo)
        return float(out) if out.ndim == 0 else out


ALL_TASKS: dict[str, TaskSpec] = {}
_BY_BACKEND: dict[tuple[str, str], TaskSpec] = {}


def register_task(spec: TaskSpec) -> TaskSpec:
    """Add ``spec`` under (name, backend); the first backend of a name becomes its default."""
    if spec.backend not in BACKENDS:
        raise EnvError(f"unknown backend {spec.backend!r}; expected one of {BACKENDS}")
    _BY_BACKEND[(spec.name, spec.backend)] = spec
    ALL_TASKS.setdefault(spec.name, spec)
    return spec


def task_name(task: str) -> str:
    """The canonical name: stripped, a trailing D4RL version (``-v2``) dropped."""
    return re.sub(r"-v\d+$", "", str(task).strip())


def get_task(task: str | TaskSpec, backend: str | None = None) -> TaskSpec:
    """The spec of ``task`` (a name, or a spec passed through) on ``backend`` (default: the
    spec's own, else the task's default). Raises ``EnvError``."""
    if isinstance(task, TaskSpec):
        if backend is None or backend == task.backend:
            return task
        task = task.name
    name = task_name(task)
    spec = ALL_TASKS.get(name)
    if spec is None:
        raise EnvError(f"unknown task {task!r}; expected ENV-KIND with ENV in "
                       f"{{{','.join(ENVS)}}} and KIND in {{{','.join(KINDS)}}}, or "
                       f"antmaze-{{umaze,umaze-diverse,medium-play,medium-diverse,large-play,"
                       f"large-diverse}}")
    if backend is None or backend == spec.backend:
        return spec
    other = _BY_BACKEND.get((name, backend))
    if other is None:
        known = [b for (n, b) in _BY_BACKEND if n == name]
        raise EnvError(f"task {name!r} has no {backend!r} backend; it has {', '.join(known)}")
    return other


def check_env(name: str) -> str:
    if name not in ENVS:
        raise EnvError(f"unknown environment {name!r}; known: {', '.join(ENVS)}")
    return name


def env_dims(name: str, backend: str = "brax") -> tuple[int, int]:
    """(obs_dim, action_dim) of a locomotion env on ``backend``, without building it."""
    if backend not in _DIMS:
        raise EnvError(f"no locomotion env on backend {backend!r}; expected one of "
                       f"{tuple(_DIMS)}")
    return _DIMS[backend][check_env(name)]


def _reference_table() -> dict:
    path = resources.files("qgdp_jax").joinpath("assets/reference_scores.json")
    with path.open() as f:
        return json.load(f)


def env_references(name: str, table: dict | None = None) -> tuple:
    """``((reference, random, expert), ...)`` of a locomotion env, from the committed table."""
    table = _reference_table() if table is None else table
    out = []
    for ref in REFERENCES:
        r = (table.get(ref) or {}).get(check_env(name))
        if r and r.get("random") is not None and r.get("expert") is not None:
            out.append((ref, float(r["random"]), float(r["expert"])))
    return tuple(out)


def _register_locomotion() -> None:
    table = _reference_table()
    for env in ENVS:
        refs = env_references(env, table)
        for backend in _DIMS:  # brax, gym (AntMaze registers its own)
            obs_dim, action_dim = _DIMS[backend][env]
            for kind in KINDS:
                register_task(TaskSpec(f"{env}-{kind}", env, kind, obs_dim, action_dim,
                                       backend=backend, reference=_DEFAULT_REFERENCE[backend],
                                       references=refs))


_register_locomotion()
