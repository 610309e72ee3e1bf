"""Orbax checkpoints of the whole agent state plus its config (JSON), resumable.

Layout: ``DIR/<step>/state`` (orbax StandardSave of the AgentState pytree, optionally with a
leading seed axis) and ``DIR/<step>/meta`` (JSON: config, obs_dim, action_dim, num_seeds and any
caller fields such as the task or the phase). ``restore`` rebuilds the abstract state from the
JSON, so a checkpoint directory is self-describing. A baseline's (``qgdp_jax.agents``) meta has
one more key, ``algo``; a qGDP meta has none (its layout predates the baselines).
"""

from __future__ import annotations

import os
from typing import Any

import jax
import orbax.checkpoint as ocp

from qgdp_jax.agent import AgentState, make_agent
from qgdp_jax.config import QGDPConfig
from qgdp_jax.util.devices import local_abstract


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable or does not match what the caller expects."""


def _manager(directory: str, max_to_keep: int | None = 3,
             create: bool = True) -> ocp.CheckpointManager:
    opts = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=create)
    return ocp.CheckpointManager(os.path.abspath(directory), options=opts)


def save(directory: str, step: int, state: AgentState, config: QGDPConfig, *, obs_dim: int,
         action_dim: int, num_seeds: int | None = None, extra: dict[str, Any] | None = None,
         max_to_keep: int | None = 3) -> str:
    """Save ``state`` (with a leading seed axis iff ``num_seeds`` is given) at ``step``.

    Orbax writes to a temporary directory and renames it on success, so an interrupted save
    never replaces a good checkpoint. Returns the checkpoint's directory.
    """
    meta = {"config": config.to_dict(), "obs_dim": int(obs_dim), "action_dim": int(action_dim),
            "num_seeds": num_seeds, "step": int(step), "extra": extra or {}}
    if not isinstance(config, QGDPConfig):
        meta["algo"] = config.algo
    with _manager(directory, max_to_keep) as mngr:
        mngr.save(int(step), args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                     meta=ocp.args.JsonSave(meta)))
        mngr.wait_until_finished()
    return os.path.join(os.path.abspath(directory), str(int(step)))


def latest_step(directory: str) -> int | None:
    """The newest complete checkpoint step in ``directory``, or None if there is none."""
    if not os.path.isdir(directory):
        return None
    with _manager(directory, create=False) as mngr:
        return mngr.latest_step()


def read_meta(directory: str, step: int | None = None) -> dict[str, Any]:
    step = _resolve_step(directory, step)
    with _manager(directory, create=False) as mngr:
        try:
            return mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:  # orbax raises several types for unreadable files
            raise CheckpointError("cannot read checkpoint metadata in "
                                  f"{directory}/{step}: {e}") from e


def _resolve_step(directory: str, step: int | None) -> int:
    if not os.path.isdir(directory):
        raise CheckpointError(f"no checkpoint directory at {directory}")
    s = latest_step(directory) if step is None else step
    if s is None:
        raise CheckpointError(f"no complete checkpoint in {directory}")
    return s


def restore(directory: str, step: int | None = None):
    """Restore (state, config, meta) from ``directory`` (newest step unless ``step`` is given)."""
    step = _resolve_step(directory, step)
    meta = read_meta(directory, step)
    algo = meta.get("algo", "qgdp")
    if algo == "qgdp":
        config = QGDPConfig.from_dict(meta["config"])
        init = make_agent(config, meta["obs_dim"], meta["action_dim"]).init
    else:
        from qgdp_jax import agents
        from qgdp_jax.agents.common import placeholder_dataset
        config = agents.config_from_dict(algo, meta["config"])
        base = agents.make_baseline(config, meta["obs_dim"], meta["action_dim"])
        data = placeholder_dataset(meta["obs_dim"], meta["action_dim"])
        init = lambda key: base.init(key, data)  # noqa: E731
    if meta.get("num_seeds"):
        init = jax.vmap(init)
        key = jax.random.split(jax.random.key(0), meta["num_seeds"])
    else:
        key = jax.random.key(0)
    # onto this process's first device (a run over several is sharded again by its driver)
    abstract = local_abstract(jax.eval_shape(init, key))
    with _manager(directory, create=False) as mngr:
        try:
            out = mngr.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract)))
        except Exception as e:
            raise CheckpointError(f"cannot restore checkpoint {directory}/{step}: {e}") from e
    return out["state"], config, meta
