"""Section 5 / appendix B toy bandits: data, ground-truth reward, metrics, and the guidance
processes of Diffuser, DQL and IDQL on the same diffusion backbone as qGDP.

Everything runs on qGDP's own pieces: the qGDP methods go through ``make_agent`` (IQL critic +
quantile net + classifier-free diffusion); the baselines reuse its ``EpsNet`` (with the null label,
i.e. an unconditional behaviour diffusion), its VP schedule, ``diffusion.cfg_loss`` and
``sampler.reverse_step``, and the qGDP-Q agent's IQL critic where they need a Q/V.

Conventions
-----------
* Bandit: the state is a constant 1-d zero, terminals are 1 (one-step episodes), so the IQL
  target is Q(s, a) = r.
* Actions are the 2-d points divided by ``ACTION_SCALE`` = 2.5 (data std ~0.9 per coordinate,
  the scale the VP schedule assumes); ``max_action`` = ``MAX_ACTION`` = 3.2 in those units,
  i.e. samples and the sampler's x0-clipping live in the box [-8, 8]^2 of the original
  coordinates, which leaves room for extrapolation beyond the outermost ring (radius 5).
  All metrics and figures are in the original (unscaled) coordinates.
* Sampling uses eq. 15's variance beta_i (``sample_variance="beta"``) with x0 clipped to the box,
  for every method (see ``SAMPLE_VARIANCE``).
* Ground-truth reward of a point p: the ring rewards R_1..R_10 linearly interpolated over the
  radius |p| between the ring radii i/2, and continued linearly with the end segments' slopes
  below radius 0.5 and beyond radius 5 (``true_reward``).
* ``diversity``: normalised angular entropy, H(angle histogram over 36 bins of 10 deg) / log 36;
  1 = uniform over angle, 0 = a single direction. ``angular_coverage`` (share of the 36 bins that
  hold at least a quarter of the uniform count) and ``radius_std`` are reported alongside.
* ``frac_outside``: share of samples with |p| > 5 + 2 * 0.2 (largest ring + two noise stds).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from qgdp_jax import diffusion, sampler
from qgdp_jax.config import QGDPConfig
from qgdp_jax.data import Dataset, make_dataset, sample_indices
from qgdp_jax.networks import MLP, sinusoidal_embedding

# ---- appendix B ------------------------------------------------------------------------
NUM_SAMPLES = 10_000
NUM_RINGS = 10
RING_SPACING = 0.5            # r_i = i / 2
POSITION_NOISE = 0.2
REWARD_NOISE = 0.2
REWARD_SETS = {
    "increasing": (1, 2, 3, 4, 5, 6, 7, 8, 9, 10),
    "decreasing": (10, 9, 8, 7, 6, 5, 4, 3, 2, 1),
    "middle": (1, 3, 5, 7, 9, 9, 7, 5, 3, 1),
}
DATASETS = tuple(REWARD_SETS)
RING_RADII = tuple(RING_SPACING * i for i in range(1, NUM_RINGS + 1))
MAX_RING_RADIUS = RING_RADII[-1]
OUTSIDE_RADIUS = MAX_RING_RADIUS + 2 * POSITION_NOISE

ACTION_SCALE = 2.5
MAX_ACTION = 3.2              # in scaled units: the box [-8, 8]^2 in original coordinates
ANGLE_BINS = 36
# Reverse-chain variance beta_i (eq. 15 as written; also QGDPConfig's default), pinned here
# for every method of the study rather than DQL's posterior variance: with T = 5 the posterior
# variance under-disperses this data (a behaviour diffusion's samples have mean radius ~2.0
# against the data's 2.77; with beta_i ~2.6).
SAMPLE_VARIANCE = "beta"


# ---- data ------------------------------------------------------------------------------
def generate(key: jax.Array, reward_set, n: int = NUM_SAMPLES):
    """Appendix B generator. Returns (points (n, 2), rewards (n,), ring index (n,) in 1..10).

    ring i ~ U{1..10}; point = (r_i cos th + 0.2 e_x, r_i sin th + 0.2 e_y), r_i = i/2,
    th ~ U(0, 2 pi); reward = R_i + 0.2 e. Pure and jittable (reward_set as an array).
    """
    k_ring, k_th, k_pos, k_r = jax.random.split(key, 4)
    ring = jax.random.randint(k_ring, (n,), 1, NUM_RINGS + 1)
    radius = RING_SPACING * ring.astype(jnp.float32)
    th = jax.random.uniform(k_th, (n,), minval=0.0, maxval=2 * math.pi)
    pts = jnp.stack([radius * jnp.cos(th), radius * jnp.sin(th)], -1)
    pts = pts + POSITION_NOISE * jax.random.normal(k_pos, (n, 2))
    rset = jnp.asarray(reward_set, jnp.float32)
    rewards = rset[ring - 1] + REWARD_NOISE * jax.random.normal(k_r, (n,))
    return pts, rewards, ring


def make_toy_dataset(points, rewards) -> Dataset:
    """The bandit as a qGDP ``Dataset``: constant state 0, scaled action, terminal 1."""
    n = points.shape[0]
    zeros = np.zeros((n, 1), np.float32)
    return make_dataset(zeros, np.asarray(points) / ACTION_SCALE, np.asarray(rewards), zeros,
                        np.ones((n,), np.float32), obs_dim=1, action_dim=2)


def true_reward(points: jax.Array, reward_set) -> jax.Array:
    """Ground truth of a point: ring rewards interpolated over radius, linear beyond both ends."""
    r = jnp.linalg.norm(points, axis=-1)
    xs = jnp.asarray(RING_RADII, jnp.float32)
    ys = jnp.asarray(reward_set, jnp.float32)
    inner = ys[0] + (r - xs[0]) * (ys[1] - ys[0]) / (xs[1] - xs[0])
    outer = ys[-1] + (r - xs[-1]) * (ys[-1] - ys[-2]) / (xs[-1] - xs[-2])
    mid = jnp.interp(r, xs, ys)
    return jnp.where(r < xs[0], inner, jnp.where(r > xs[-1], outer, mid))


def sample_metrics(points, reward_set) -> dict[str, float]:
    """Metrics of one batch of generated points (original coordinates)."""
    p = np.asarray(points, np.float64)
    n = p.shape[0]
    radius = np.linalg.norm(p, axis=-1)
    angle = np.arctan2(p[:, 1], p[:, 0])
    hist, _ = np.histogram(angle, bins=ANGLE_BINS, range=(-math.pi, math.pi))
    prob = hist / max(n, 1)
    nz = prob[prob > 0]
    entropy = float(-(nz * np.log(nz)).sum() / math.log(ANGLE_BINS))
    coverage = float((hist >= 0.25 * n / ANGLE_BINS).mean())
    return {
        "n": int(n),
        "mean_reward": float(np.asarray(true_reward(jnp.asarray(p, jnp.float32),
                                                    reward_set)).mean()),
        "mean_radius": float(radius.mean()),
        "radius_std": float(radius.std()),
        "frac_outside": float((radius > OUTSIDE_RADIUS).mean()),
        "diversity": entropy,
        "angular_coverage": coverage,
    }


# ---- shared diffusion backbone (unconditional = the EpsNet's null label) ---------------------
def uncond_eps(eps_module, params, a_t, t, states):
    b = a_t.shape[0]
    return eps_module.apply({"params": params}, a_t, t, jnp.zeros((b,), jnp.float32),
                            jnp.ones((b,), bool), states)


def uncond_chain(eps_module, sched: diffusion.Schedule, params, key, states, cfg: QGDPConfig,
                 guide: Callable | None = None):
    """The reverse chain of ``sampler.sample_actions`` with the unconditional noise only (one
    network call per step instead of the stacked [cond; null] pair), with an optional Diffuser
    guide ``guide(a_t, t_index) -> a_t'`` applied before each step. Differentiable in params."""
    b = states.shape[0]
    k_init, k_steps = jax.random.split(key)
    a = jax.random.normal(k_init, (b, 2))
    step_keys = jax.random.split(k_steps, sched.num_steps)

    def body(a, i):
        t_index = sched.num_steps - 1 - i
        if guide is not None:
            a = guide(a, t_index)
        t = jnp.full((b,), t_index, jnp.int32)
        eps = uncond_eps(eps_module, params, a, t, states)
        noise = jax.random.normal(step_keys[i], a.shape)
        a = sampler.reverse_step(sched, a, t_index, eps, noise, clip_denoised=cfg.clip_denoised,
                                 sample_variance=cfg.sample_variance, max_action=cfg.max_action)
        return a, None

    a, _ = jax.lax.scan(body, a, jnp.arange(sched.num_steps))
    return jnp.clip(a, -cfg.max_action, cfg.max_action)


def _adam_scan(loss_fn, params, tx, key, num_steps):
    """num_steps Adam steps of loss_fn(params, key) -> (loss, metrics) in one lax.scan."""

    def body(carry, k):
        p, opt = carry
        grads, m = jax.grad(loss_fn, has_aux=True)(p, k)
        updates, opt = tx.update(grads, opt, p)
        return (optax.apply_updates(p, updates), opt), m

    (params, _), metrics = jax.lax.scan(body, (params, tx.init(params)),
                                        jax.random.split(key, num_steps))
    return params, jax.tree.map(lambda x: x[-max(1, num_steps // 10):].mean(), metrics)


def bc_loss(eps_module, sched, params, key, actions, states):
    """Eq. 14 with every label null (label_dropout = 1): behaviour cloning."""
    eps_fn = lambda *args: eps_module.apply({"params": params}, *args)
    return diffusion.cfg_loss(eps_fn, sched, key, actions, states,
                              jnp.zeros((actions.shape[0],), jnp.float32), 1.0)


def train_bc(eps_module, sched, cfg: QGDPConfig, params, dataset: Dataset, key, num_steps: int):
    """Unconditional behaviour diffusion (shared by the Diffuser and IDQL baselines)."""
    n = dataset.observations.shape[0]

    def loss(p, k):
        k_i, k_l = jax.random.split(k)
        idx = sample_indices(k_i, n, cfg.batch_size)
        return bc_loss(eps_module, sched, p, k_l, dataset.actions[idx], dataset.observations[idx])

    return _adam_scan(loss, params, optax.adam(cfg.learning_rate), key, num_steps)


# ---- Diffuser: gradient of a reward model of the noised sample -------------------------------
@dataclasses.dataclass(frozen=True)
class RewardNet:
    """J(a_t, t): reward predicted from a noised action and its step (Diffuser's value net)."""

    hidden_dim: int
    num_layers: int
    embed_dim: int

    @property
    def mlp(self) -> MLP:
        return MLP(self.hidden_dim, self.num_layers, 1)

    def features(self, a_t, t):
        return jnp.concatenate([a_t, sinusoidal_embedding(t, self.embed_dim)], -1)

    def init(self, key):
        return self.mlp.init(key, self.features(jnp.zeros((1, 2)),
                                                jnp.zeros((1,), jnp.int32)))["params"]

    def apply(self, params, a_t, t):
        return self.mlp.apply({"params": params}, self.features(a_t, t))[..., 0]


def train_reward_net(net: RewardNet, sched, cfg: QGDPConfig, params, dataset: Dataset, key,
                     num_steps: int):
    """MSE of J(q_sample(a, t), t) against r over t ~ U{0..T-1} (Diffuser's guide training)."""
    n = dataset.observations.shape[0]

    def loss(p, k):
        k_i, k_t, k_e = jax.random.split(k, 3)
        idx = sample_indices(k_i, n, cfg.batch_size)
        a = dataset.actions[idx]
        t = jax.random.randint(k_t, (a.shape[0],), 0, sched.num_steps)
        a_t = diffusion.q_sample(sched, a, t, jax.random.normal(k_e, a.shape))
        l = jnp.mean(jnp.square(net.apply(p, a_t, t) - dataset.rewards[idx]))
        return l, {"reward_loss": l}

    return _adam_scan(loss, params, optax.adam(cfg.learning_rate), key, num_steps)


DIFFUSER_GUIDE_STEPS = 2      # Diffuser's n_guide_steps


def diffuser_sample(eps_module, sched, cfg, bc_params, net: RewardNet, reward_params, key,
                    states, scale):
    """Diffuser's guided sampling: before each reverse step, ``DIFFUSER_GUIDE_STEPS`` times
    a_t <- a_t + scale * var_t * grad_a J(a_t, t), var_t the sampler's variance at step t (beta_t
    for ``sample_variance="beta"``, else the clipped posterior variance); Diffuser's
    scale_grad_by_std, with t_stopgrad = 0, i.e. guided at every step."""
    if cfg.sample_variance == "beta":
        var = sched.betas
    else:
        var = sched.posterior_variance.at[0].set(sched.posterior_variance[1])
    grad_j = jax.grad(lambda a, t: net.apply(reward_params, a, t).sum())

    def guide(a, t_index):
        t = jnp.full((a.shape[0],), t_index, jnp.int32)
        for _ in range(DIFFUSER_GUIDE_STEPS):
            a = a + scale * var[t_index] * grad_j(a, t)
        return a

    return uncond_chain(eps_module, sched, bc_params, key, states, cfg, guide)


# ---- DQL: BC loss + eta * (-Q of the denoised action) ---------------------------------------
def train_dql(eps_module, sched, cfg: QGDPConfig, q_fn: Callable, params, dataset: Dataset, key,
              eta, num_steps: int):
    """DQL's actor loss L = L_bc + eta * (-mean Q(s, a0) / stop_grad(mean |Q(s, a0)|)), a0 drawn
    through the whole (differentiable) reverse chain. ``q_fn(s, a) -> (B,)`` is a frozen critic
    (the min of the two IQL Q nets: for a bandit, DQL's critic also regresses Q = r).
    Warm-started from ``params`` (the behaviour diffusion). vmap over eta for a sweep."""
    n = dataset.observations.shape[0]

    def loss(p, k):
        k_i, k_l, k_s = jax.random.split(k, 3)
        idx = sample_indices(k_i, n, cfg.batch_size)
        s = dataset.observations[idx]
        l_bc, _ = bc_loss(eps_module, sched, p, k_l, dataset.actions[idx], s)
        a0 = uncond_chain(eps_module, sched, p, k_s, s, cfg)
        q = q_fn(s, a0)
        l_q = -q.mean() / jax.lax.stop_gradient(jnp.abs(q).mean())
        return l_bc + eta * l_q, {"bc_loss": l_bc, "q_loss": l_q}

    return _adam_scan(loss, params, optax.adam(cfg.learning_rate), key, num_steps)


# ---- IDQL: behaviour candidates resampled with critic weights -------------------------------
IDQL_CANDIDATES = 32


def idql_sample(eps_module, sched, cfg, bc_params, q_fn, v_fn, key, states, inv_temperature,
                num_candidates: int = IDQL_CANDIDATES):
    """IDQL's policy extraction: ``num_candidates`` behaviour-diffusion samples per state, one
    drawn with probability softmax(inv_temperature * (Q - V)) (0 -> behaviour cloning,
    large -> argmax of Q over the candidates)."""
    b = states.shape[0]
    k_c, k_pick = jax.random.split(key)
    s_rep = jnp.repeat(states, num_candidates, axis=0)
    cand = uncond_chain(eps_module, sched, bc_params, k_c, s_rep, cfg)
    adv = (q_fn(s_rep, cand) - v_fn(s_rep)).reshape(b, num_candidates)
    pick = jax.random.categorical(k_pick, inv_temperature * adv, axis=-1)
    return cand.reshape(b, num_candidates, 2)[jnp.arange(b), pick]


# ---- study settings --------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class StudySettings:
    """Step counts, sizes and sweeps of one toy study (full run or --quick).

    Sweeps (one summary record each): qGDP-Q / qGDP-GeQ over ``q_grid`` x ``guidance_grid``
    (param "q", guidance = lambda); Diffuser over ``diffuser_scales`` (param "scale": the factor
    of the variance-scaled reward gradient, 0 = behaviour diffusion); DQL over ``dql_etas``
    (param "eta": weight of the normalised -Q term, one warm-started run each); IDQL over
    ``idql_inv_temperatures`` (param "inv_temperature": beta in softmax(beta (Q - V)) over
    ``IDQL_CANDIDATES`` candidates, 0 = behaviour diffusion).

    ``num_seeds`` seeds ``seed, seed + 1, ...`` each draw their own data, initialisations and
    noise; they run as one vmapped program per stage. ``label_unit`` is the qGDP agents'
    ``QGDPConfig.label_unit``; ``baselines=False`` trains and samples the two qGDP methods only
    (the baselines never read a label, so a label-unit ablation does not need them).
    """

    critic_steps: int = 2000
    actor_steps: int = 4000
    bc_steps: int = 4000
    reward_steps: int = 3000
    dql_steps: int = 800
    num_samples: int = 1000
    hidden_dim: int = 128
    batch_size: int = 256
    learning_rate: float = 1e-3
    q_grid: tuple = (0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3)
    guidance_grid: tuple = (0.3, 1.0, 3.0)
    diffuser_scales: tuple = (0.0, 0.1, 0.3, 1.0, 3.0)
    dql_etas: tuple = (0.01, 0.03, 0.1, 0.3)
    idql_inv_temperatures: tuple = (0.0, 0.3, 1.0, 3.0, 10.0)
    seed: int = 0
    num_seeds: int = 5
    label_unit: str = "lower"
    baselines: bool = True
    datasets: tuple = DATASETS

    def qgdp_config(self, variant: str) -> QGDPConfig:
        return QGDPConfig(variant=variant, batch_size=self.batch_size, hidden_dim=self.hidden_dim,
                          learning_rate=self.learning_rate, critic_steps=self.critic_steps,
                          actor_steps=self.actor_steps, max_action=MAX_ACTION,
                          sample_variance=SAMPLE_VARIANCE, label_unit=self.label_unit)


FULL = StudySettings()
QUICK = StudySettings(critic_steps=300, actor_steps=600, bc_steps=600, reward_steps=400,
                      dql_steps=100, num_samples=256, q_grid=(0.5, 0.7, 0.9, 1.0, 1.1, 1.3),
                      num_seeds=2)

# sample_metrics keys averaged over seeds (``n`` is the same for every seed)
SEED_METRICS = ("mean_reward", "mean_radius", "radius_std", "frac_outside", "diversity",
                "angular_coverage")
PER_SEED_KEYS = ("mean_reward", "frac_outside")


def seed_summary(per_seed: list[dict]) -> dict[str, Any]:
    """Mean and std (numpy's, ddof 0) over seeds of each ``SEED_METRICS`` entry: ``m``, ``m_std``;
    ``per_seed`` keeps the seeds' own ``PER_SEED_KEYS`` values."""
    out: dict[str, Any] = {"n": per_seed[0]["n"], "num_seeds": len(per_seed)}
    for k in SEED_METRICS:
        v = np.asarray([m[k] for m in per_seed], np.float64)
        out[k], out[f"{k}_std"] = float(v.mean()), float(v.std())
    out["per_seed"] = {k: [float(m[k]) for m in per_seed] for k in PER_SEED_KEYS}
    return out


def record(dataset: str, method: str, param: str, value: float, guidance, points_per_seed,
           extra: dict | None = None) -> dict[str, Any]:
    """One summary record: a setting's metrics over seeds. points_per_seed (S, n, 2)."""
    rec = {"dataset": dataset, "method": method, "param": param, "value": float(value),
           "guidance": None if guidance is None else float(guidance)}
    rset = REWARD_SETS[dataset]
    rec.update(seed_summary([sample_metrics(p, rset) for p in points_per_seed]))
    if extra:
        rec.update(extra)
    return rec


# ---- the whole study -------------------------------------------------------------------------
QGDP_METHODS = {"qgdp-q": "q", "qgdp-geq": "geq"}
METHODS = ("diffuser", "dql", "idql", "qgdp-q", "qgdp-geq")
SWEEP_PARAM = {"qgdp-q": "q", "qgdp-geq": "q", "diffuser": "scale", "dql": "eta",
               "idql": "inv_temperature"}
QGDP_STAGES, BASELINE_STAGES = 6, 5   # progress() calls per dataset


def run_study(settings: StudySettings = FULL, progress: Callable[[str], None] = lambda s: None):
    """Train and sample all five methods on the three datasets, ``num_seeds`` seeds at once.

    Returns (records, samples, info): ``records`` the summary.json list (mean/std over seeds);
    ``samples`` maps (dataset, method, value, guidance) -> the first seed's generated points
    (n, 2) in original coordinates; ``data`` in info maps dataset -> the first seed's (points,
    rewards); info also holds stage times (s) and each seed's final losses.
    ``progress(stage)`` is called after each stage (for a progress bar).

    Seed ``seed + i`` draws every key exactly as a one-seed study of that seed would; each stage is
    one jitted ``vmap`` over the seeds, compiled once for the three datasets (same shapes).
    """
    import time
    from qgdp_jax.agent import make_agent

    st = settings
    if st.num_seeds < 1:
        raise ValueError(f"num_seeds must be >= 1, got {st.num_seeds}")
    agents = {m: make_agent(st.qgdp_config(v), 1, 2) for m, v in QGDP_METHODS.items()}
    agent_q = agents["qgdp-q"]
    cfg = agent_q.config
    eps_module, sched = agent_q.networks.eps, agent_q.schedule
    rnet = RewardNet(cfg.hidden_dim, cfg.num_layers, cfg.embed_dim)
    n = st.num_samples
    states = jnp.zeros((n, 1))
    qs = jnp.asarray(st.q_grid, jnp.float32)
    lams = jnp.asarray(st.guidance_grid, jnp.float32)
    vjit = lambda f, in_axes=0: jax.jit(jax.vmap(f, in_axes=in_axes))   # over seeds

    init = {m: vjit(a.init) for m, a in agents.items()}
    critic_scan = {m: vjit(lambda s, d, k, a=a: a.critic_scan(s, d, k, st.critic_steps))
                   for m, a in agents.items()}
    actor_scan = {m: vjit(lambda s, d, c, k, a=a: a.actor_scan(s, d, c, k, st.actor_steps))
                  for m, a in agents.items()}
    label_counts = {m: vjit(a.label_counts) for m, a in agents.items()}

    def qgdp_grid(agent):
        def grid(params, key):
            keys = jax.random.split(key, lams.shape[0] * qs.shape[0]).reshape(
                lams.shape[0], qs.shape[0], -1)
            per_q = jax.vmap(lambda q, k, lam: agent.sample(params, states, q, lam, k),
                             in_axes=(0, 0, None))
            return jax.vmap(lambda ks, lam: per_q(qs, ks, lam))(keys, lams)  # (L, Q, n, 2)
        return vjit(grid)

    sample_grid = {m: qgdp_grid(a) for m, a in agents.items()}
    bc_init = vjit(lambda k: agent_q.init(k).actor.params)
    bc_train = vjit(lambda p, d, k: train_bc(eps_module, sched, cfg, p, d, k, st.bc_steps))
    reward_init = vjit(rnet.init)
    reward_train = vjit(lambda p, d, k: train_reward_net(rnet, sched, cfg, p, d, k,
                                                         st.reward_steps))

    def q_fn_of(critic_params):
        return lambda s, a: agent_q.q_value(critic_params, s, a)

    def v_fn_of(critic_params):
        return lambda s: agent_q.value(critic_params, s)

    etas = jnp.asarray(st.dql_etas, jnp.float32)
    dql_train = vjit(jax.vmap(
        lambda p, d, k, eta, qp: train_dql(eps_module, sched, cfg, q_fn_of(qp), p, d, k, eta,
                                           st.dql_steps),
        in_axes=(None, None, 0, 0, None)), in_axes=(0, 0, 0, None, 0))
    dql_sample = vjit(jax.vmap(lambda p, k: uncond_chain(eps_module, sched, p, k, states, cfg)))
    scales = jnp.asarray(st.diffuser_scales, jnp.float32)
    diff_sample = vjit(jax.vmap(
        lambda bp, rp, k, sc: diffuser_sample(eps_module, sched, cfg, bp, rnet, rp, k, states, sc),
        in_axes=(None, None, 0, 0)), in_axes=(0, 0, 0, None))
    betas = jnp.asarray(st.idql_inv_temperatures, jnp.float32)
    idql = vjit(jax.vmap(
        lambda bp, qp, vp, k, b: idql_sample(eps_module, sched, cfg, bp, q_fn_of(qp), v_fn_of(vp),
                                             k, states, b),
        in_axes=(None, None, None, 0, 0)), in_axes=(0, 0, 0, 0, None))
    split_each = lambda ks, num: jax.vmap(lambda k: jax.random.split(k, num))(ks)  # (S, num, 2)

    records, samples = [], {}
    info: dict[str, Any] = {"times_s": {}, "data": {}, "losses": {}, "data_metrics": {},
                            "seeds": [st.seed + i for i in range(st.num_seeds)]}
    raw = lambda x: np.asarray(x, np.float64) * ACTION_SCALE
    per_seed_floats = lambda tree: {k: [float(x) for x in np.ravel(v)] for k, v in tree.items()}

    def timed(name, t0):
        info["times_s"][name] = info["times_s"].get(name, 0.0) + time.time() - t0
        progress(name)
        return time.time()

    def add(ds_name, method, param, values, guidance, pts):
        """pts (S, len(values), n, 2) scaled; records one setting per value."""
        for i, v in enumerate(values):
            p = raw(pts[:, i])
            samples[(ds_name, method, float(v), guidance)] = p[0]
            records.append(record(ds_name, method, param, v, guidance, p))

    roots = jnp.stack([jax.random.PRNGKey(s) for s in info["seeds"]])
    gen = jax.jit(jax.vmap(generate, in_axes=(0, None)))
    for d_i, ds_name in enumerate(st.datasets):
        rset = REWARD_SETS[ds_name]
        # (S, 32, 2): column j is every seed's j-th key, as a one-seed study draws them
        key_table = jax.vmap(lambda r: jax.random.split(jax.random.fold_in(r, d_i), 32))(roots)
        keys = iter(key_table[:, j] for j in range(key_table.shape[1]))
        pts, rew, _ = gen(next(keys), jnp.asarray(rset, jnp.float32))
        pts, rew = np.asarray(pts), np.asarray(rew)
        info["data"][ds_name] = (pts[0], rew[0])
        seed_sets = [make_toy_dataset(p, r) for p, r in zip(pts, rew)]
        dataset = jax.tree.map(lambda *xs: jnp.stack(xs), *seed_sets)
        t0 = time.time()
        # qGDP-Q and qGDP-GeQ: the library's own path
        trained = {}
        for m in agents:
            state = init[m](next(keys))
            state, cm = critic_scan[m](state, dataset, next(keys))
            jax.block_until_ready(state)
            t0 = timed(f"{m} critic", t0)
            counts = label_counts[m](state, dataset)
            state, am = actor_scan[m](state, dataset, counts, next(keys))
            jax.block_until_ready(state)
            t0 = timed(f"{m} actor", t0)
            trained[m] = state
            info["losses"][f"{ds_name}/{m}"] = per_seed_floats({**cm, **am})
            grid = np.asarray(sample_grid[m](state.actor.params, next(keys)))  # (S, L, Q, n, 2)
            for li, lam in enumerate(st.guidance_grid):
                add(ds_name, m, "q", st.q_grid, float(lam), grid[:, li])
            t0 = timed(f"{m} sample", t0)
        info["data_metrics"][ds_name] = seed_summary([sample_metrics(p, rset) for p in pts])
        if not st.baselines:
            continue
        critic = trained["qgdp-q"].critic
        # shared behaviour diffusion (Diffuser, IDQL; DQL's warm start)
        bc_params, bm = bc_train(bc_init(next(keys)), dataset, next(keys))
        jax.block_until_ready(bc_params)
        t0 = timed("behaviour diffusion", t0)
        # Diffuser
        rparams, rm = reward_train(reward_init(next(keys)), dataset, next(keys))
        jax.block_until_ready(rparams)
        t0 = timed("diffuser reward net", t0)
        out = np.asarray(diff_sample(bc_params, rparams, split_each(next(keys), len(scales)),
                                     scales))
        add(ds_name, "diffuser", "scale", st.diffuser_scales, None, out)
        t0 = timed("diffuser sample", t0)
        # DQL (warm-started from the behaviour diffusion, one run per eta, vmapped)
        dparams, dm = dql_train(bc_params, dataset, split_each(next(keys), len(etas)), etas,
                                critic.target_q)
        out = np.asarray(dql_sample(dparams, split_each(next(keys), len(etas))))
        add(ds_name, "dql", "eta", st.dql_etas, None, out)
        t0 = timed("dql", t0)
        # IDQL
        out = np.asarray(idql(bc_params, critic.target_q, critic.params,
                              split_each(next(keys), len(betas)), betas))
        add(ds_name, "idql", "inv_temperature", st.idql_inv_temperatures, None, out)
        t0 = timed("idql", t0)
        info["losses"][f"{ds_name}/baselines"] = {
            "bc_loss": per_seed_floats(bm)["diffusion_loss"],
            "reward_loss": per_seed_floats(rm)["reward_loss"],
            **{f"dql_bc_loss_eta{e}": [float(x) for x in np.asarray(dm["bc_loss"])[:, i]]
               for i, e in enumerate(st.dql_etas)}}
    return records, samples, info


# ---- figures ---------------------------------------------------------------------------------
METHOD_TITLES = {"diffuser": "Diffuser", "dql": "DQL", "idql": "IDQL", "qgdp-q": "qGDP-Q",
                 "qgdp-geq": "qGDP-GeQ"}
FIG2_Q = (0.5, 0.7, 0.9, 1.0, 1.1, 1.3)
FIG2_GUIDANCE = 1.0
FIG3_Q = (0.5, 0.7, 1.0, 1.3)
FIG3_GUIDANCE = (0.3, 1.0, 3.0)
PLOT_POINTS = 300
LIM = 8.0


def _panel(ax, background, title=None):
    import matplotlib.pyplot as plt
    ax.scatter(background[:, 0], background[:, 1], s=1, c="0.85", rasterized=True)
    ax.add_patch(plt.Circle((0, 0), OUTSIDE_RADIUS, fill=False, ls="--", lw=0.6, color="0.4"))
    ax.set_xlim(-LIM, LIM), ax.set_ylim(-LIM, LIM), ax.set_aspect("equal")
    ax.set_xticks([]), ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)


def _overlay(ax, groups, cmap_name="plasma"):
    """groups: list of (label, points); coloured in order along the colormap."""
    import matplotlib.pyplot as plt
    cmap = plt.get_cmap(cmap_name)
    for i, (label, p) in enumerate(groups):
        c = cmap(0.05 + 0.85 * i / max(len(groups) - 1, 1))
        ax.scatter(p[:PLOT_POINTS, 0], p[:PLOT_POINTS, 1], s=2, color=c, label=label,
                   rasterized=True)
    ax.legend(fontsize=5, markerscale=3, loc="upper right", handletextpad=0.1, borderpad=0.2,
              labelspacing=0.15, framealpha=0.7)


def plot_figure1(data, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = [d for d in DATASETS if d in data]
    fig, axes = plt.subplots(1, len(names), figsize=(4 * len(names), 4), constrained_layout=True,
                             squeeze=False)
    for ax, name in zip(axes[0], names):
        pts, rew = data[name]
        sc = ax.scatter(pts[:, 0], pts[:, 1], c=rew, s=1, cmap="viridis", rasterized=True)
        ax.set_aspect("equal"), ax.set_title(f"{name} (10,000 samples)", fontsize=10)
        fig.colorbar(sc, ax=ax, shrink=0.8, label="reward")
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_figure2(data, samples, settings: StudySettings, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = [d for d in DATASETS if d in data]
    fig, axes = plt.subplots(len(names), 5, figsize=(15, 3.1 * len(names)),
                             constrained_layout=True, squeeze=False)
    sweeps = {"diffuser": ("scale", settings.diffuser_scales),
              "dql": ("eta", settings.dql_etas),
              "idql": ("1/T", settings.idql_inv_temperatures)}
    for r, ds in enumerate(names):
        for c, m in enumerate(METHODS):
            ax = axes[r, c]
            if m in sweeps:
                name, vals = sweeps[m]
                groups = [(f"{name}={v:g}", samples[(ds, m, float(v), None)]) for v in vals]
                title = f"{ds} / {METHOD_TITLES[m]}"
            else:
                qv = [q for q in FIG2_Q if q in settings.q_grid]
                groups = [(f"q={q:g}", samples[(ds, m, float(q), FIG2_GUIDANCE)]) for q in qv]
                title = f"{ds} / {METHOD_TITLES[m]} (lambda={FIG2_GUIDANCE:g})"
            _panel(ax, data[ds][0], title)
            _overlay(ax, groups)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_figure3(data, samples, settings: StudySettings, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    lams = [l for l in FIG3_GUIDANCE if l in settings.guidance_grid]
    fig, axes = plt.subplots(2, len(lams), figsize=(3.3 * len(lams), 6.6), constrained_layout=True,
                             squeeze=False)
    qv = [q for q in FIG3_Q if q in settings.q_grid]
    for r, m in enumerate(("qgdp-q", "qgdp-geq")):
        for c, lam in enumerate(lams):
            ax = axes[r, c]
            _panel(ax, data["increasing"][0], f"increasing / {METHOD_TITLES[m]}, lambda={lam:g}")
            _overlay(ax, [(f"q={q:g}", samples[("increasing", m, float(q), float(lam))])
                          for q in qv])
    fig.savefig(path, dpi=80)
    plt.close(fig)


REWARD_Q_GUIDANCE = (0.3, 1.0, 3.0)


def reward_curves(records, method: str, dataset: str, guidance: float):
    """(q values, mean_reward mean over seeds, std over seeds) of one qGDP sweep, sorted by q."""
    rows = sorted((r["value"], r["mean_reward"], r.get("mean_reward_std", 0.0)) for r in records
                  if r["method"] == method and r["dataset"] == dataset
                  and r["guidance"] == guidance)
    return tuple(np.asarray(c, np.float64) for c in zip(*rows)) if rows else None


def plot_reward_vs_q(runs: dict, path):
    """Mean reward vs q with +-1 std bands over seeds, rows qGDP-Q / qGDP-GeQ, columns datasets.

    ``runs`` maps a legend name (e.g. the label unit) to a summary.json record list; each run is
    drawn in its own line style, each lambda in its own colour."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    styles = ("-", "--", ":", "-.")
    colours = dict(zip(REWARD_Q_GUIDANCE, ("tab:blue", "tab:orange", "tab:red")))
    present = {r["dataset"] for records in runs.values() for r in records}
    names = [d for d in DATASETS if d in present]
    fig, axes = plt.subplots(2, len(names), figsize=(4 * len(names), 6.4),
                             constrained_layout=True, squeeze=False)
    for r, m in enumerate(QGDP_METHODS):
        for c, ds in enumerate(names):
            ax = axes[r, c]
            for (name, records), ls in zip(runs.items(), styles):
                for lam, colour in colours.items():
                    curve = reward_curves(records, m, ds, lam)
                    if curve is None:
                        continue
                    q, mu, sd = curve
                    ax.plot(q, mu, ls, color=colour, lw=1.2, label=f"{name}, lambda={lam:g}")
                    ax.fill_between(q, mu - sd, mu + sd, color=colour, alpha=0.15, lw=0)
            ax.axvline(1.0, color="0.5", lw=0.6, ls=":")
            ax.axhline(max(REWARD_SETS[ds]), color="0.5", lw=0.6, ls=":")
            ax.set_title(f"{ds} / {METHOD_TITLES[m]}", fontsize=9)
            ax.set_xlabel("q"), ax.set_ylabel("mean reward (mean +- std over seeds)")
            ax.tick_params(labelsize=7)
    axes[0, 0].legend(fontsize=6)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def markdown_tables(records) -> str:
    """The study's tables as markdown, every cell ``mean ± std`` over seeds: mean reward vs q for
    qGDP-Q / qGDP-GeQ per dataset and lambda, the share outside radius 5.4 on 'increasing', and
    each baseline's sweep."""
    def cell(r, k, fmt="{:.2f}"):
        return f"{fmt.format(r[k])} ± {fmt.format(r.get(k + '_std', 0.0))}"

    seeds = sorted({r.get("num_seeds", 1) for r in records})
    out = [f"Seeds per setting: {', '.join(map(str, seeds))}; "
           "cells are mean ± std over seeds.", ""]
    qv = sorted({r["value"] for r in records if r["method"] in QGDP_METHODS})
    head = "| dataset | method | λ | " + " | ".join(f"q={q:g}" for q in qv) + " |"
    rule = "|---" * (3 + len(qv)) + "|"
    for metric, only in (("mean_reward", None), ("frac_outside", "increasing")):
        out += [f"**{metric}**" + (f" ({only})" if only else ""), "", head, rule]
        for ds in DATASETS:
            if only and ds != only:
                continue
            for m in QGDP_METHODS:
                lams = sorted({r["guidance"] for r in records if r["method"] == m
                               and r["dataset"] == ds})
                for lam in lams:
                    row = {r["value"]: r for r in records if r["method"] == m
                           and r["dataset"] == ds and r["guidance"] == lam}
                    out.append(f"| {ds} | {METHOD_TITLES[m]} | {lam:g} | "
                               + " | ".join(cell(row[q], metric) if q in row else "" for q in qv)
                               + " |")
        out.append("")
    base = [r for r in records if r["method"] not in QGDP_METHODS]
    if base:
        out += ["**baselines** (mean_reward; frac_outside)", "",
                "| dataset | method | setting | mean_reward | frac_outside |",
                "|---|---|---|---|---|"]
        for r in base:
            out.append(f"| {r['dataset']} | {METHOD_TITLES[r['method']]} | {r['param']} "
                       f"{r['value']:g} | {cell(r, 'mean_reward')} | {cell(r, 'frac_outside')} |")
        out.append("")
    return "\n".join(out)
