"""Networks of appendix C.1: 3 x 256 Mish MLPs, sinusoidal embeddings, a vmapped Q ensemble,
a non-crossing quantile head and the conditional noise-prediction network
eps_theta(a^i | s, y, i)."""

from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


def mish(x: jax.Array) -> jax.Array:
    """Mish activation x * tanh(softplus(x)) (Misra 2019), as in the paper's MLPs."""
    return x * jnp.tanh(jax.nn.softplus(x))


@jax.custom_vjp
def mish_recompute(x: jax.Array) -> jax.Array:
    """``mish`` whose backward pass keeps only the input x and recomputes the rest from it.

    The same function and (mathematically) the same gradient, tanh(sp) + x (1 - tanh(sp)^2)
    sigmoid(x) with sp = softplus(x); autodiff of ``mish`` instead saves its intermediates for
    the backward, i.e. more activation tensors written and read per layer (the steps are
    memory-bound at several seeds: docs/results/bench.md)."""
    return mish(x)


def _mish_fwd(x):
    return mish(x), x


def _mish_bwd(x, g):
    t = jnp.tanh(jax.nn.softplus(x))
    return (g * (t + x * (1.0 - t * t) * jax.nn.sigmoid(x)),)


mish_recompute.defvjp(_mish_fwd, _mish_bwd)


def _activation(recompute_mish: bool):
    return mish_recompute if recompute_mish else mish


def sinusoidal_embedding(x: jax.Array, dim: int, max_period: float = 10_000.0) -> jax.Array:
    """Transformer-style sinusoidal embedding (DQL's SinusoidalPosEmb).

    x: (...,) float or int -> (..., dim) with [sin(x w_k), cos(x w_k)],
    w_k = max_period^(-k/(dim/2-1)).
    The lowest frequencies are near-linear in x, which is what lets a label q > 1 extrapolate.
    """
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / max(half - 1, 1))
    args = jnp.asarray(x, jnp.float32)[..., None] * freqs
    return jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)


class MLP(nn.Module):
    """``num_layers`` hidden Dense layers of width ``hidden_dim`` with Mish (or ReLU, as the
    IQL / TD3+BC / BC baselines use), then a linear output."""

    hidden_dim: int = 256
    num_layers: int = 3
    out_dim: int = 1
    recompute_mish: bool = False  # QGDPConfig.mish_backward == "recompute"
    activation: str = "mish"  # "mish" | "relu"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = jax.nn.relu if self.activation == "relu" else _activation(self.recompute_mish)
        for _ in range(self.num_layers):
            x = act(nn.Dense(self.hidden_dim)(x))
        return nn.Dense(self.out_dim)(x)


@jax.custom_jvp
def _running_max(v: jax.Array) -> jax.Array:
    """max(v_1..v_k) along the last axis, with the identity as its derivative."""
    return jax.lax.cummax(v, axis=v.ndim - 1)


@_running_max.defjvp
def _running_max_jvp(primals, tangents):
    return _running_max(primals[0]), tangents[0]


def monotone_quantiles(raw: jax.Array) -> jax.Array:
    """Non-crossing quantiles from a raw head (..., N): base + cumsum(softplus(gaps)).

    What holds in float32, for every input and parameter value: v_1 <= v_2 <= ... <= v_N
    (non-decreasing). Strict order holds only while each gap survives rounding: softplus
    underflows to 0 for very negative raw gaps, and a gap below half an ulp of the running sum
    vanishes (raw [5, -17] already gives v_1 == v_2). Ties are harmless to the labels, which
    count the quantiles a Q value strictly exceeds (eq. 12): a Q above a tied value exceeds
    every copy of it, so the exceeded set stays {0..k-1}, as eq. 13 needs.

    A cumulative sum summed in another order than left to right (as XLA may do for long ones
    on a GPU) can come out one ulp below its predecessor, so it passes through a running max.
    That changes no value of a sum that is already non-decreasing, and its derivative is taken
    as the identity, so values and gradients are those of base + cumsum(softplus(gaps)).
    """
    base, gaps = raw[..., :1], jax.nn.softplus(raw[..., 1:])
    return _running_max(jnp.concatenate([base, base + jnp.cumsum(gaps, axis=-1)], axis=-1))


class QuantileMLP(nn.Module):
    """N quantiles of Q(s, a), a ~ behaviour policy, as a function of s: an MLP with a
    ``monotone_quantiles`` head, so quantile crossing is prevented by construction.
    (B, S) -> (B, N).
    """

    num_quantiles: int
    hidden_dim: int = 256
    num_layers: int = 3

    @nn.compact
    def __call__(self, s: jax.Array) -> jax.Array:
        return monotone_quantiles(MLP(self.hidden_dim, self.num_layers, self.num_quantiles)(s))


class EpsNet(nn.Module):
    """Conditional noise predictor eps_theta(a^i | s, y, i) (eq. 14).

    Inputs: noisy action (B, A), step i (B,) int in [0, T), label y (B,) float in quantile
    units, is_null (B,) bool (classifier-free null label), state (B, S). Output: (B, A).
    The null label is a learned embedding vector that replaces the label embedding.
    """

    action_dim: int
    hidden_dim: int = 256
    num_layers: int = 3
    embed_dim: int = 16
    label_scale: float = 10.0
    recompute_mish: bool = False

    @nn.compact
    def __call__(self, a_t, t, label, is_null, s):
        # The step and label embeddings have the same Dense(2e)-Mish-Dense(e) shape, so they run
        # as one 2-member vmapped block (separate weights, half the kernel launches).
        sin = jnp.stack([sinusoidal_embedding(t, self.embed_dim),
                         sinusoidal_embedding(label * self.label_scale, self.embed_dim)])
        embed = nn.vmap(_EmbedMLP, variable_axes={"params": 0}, split_rngs={"params": True},
                        in_axes=0, out_axes=0, axis_size=2)(self.embed_dim, self.recompute_mish,
                                                            name="embed")
        t_emb, y_emb = embed(sin)
        null = self.param("null_embedding", nn.initializers.normal(1.0), (self.embed_dim,))
        y_emb = jnp.where(is_null[..., None], null, y_emb)
        h = jnp.concatenate([a_t, t_emb, y_emb, s], axis=-1)
        return MLP(self.hidden_dim, self.num_layers, self.action_dim, self.recompute_mish)(h)


class _EmbedMLP(nn.Module):
    embed_dim: int
    recompute_mish: bool = False

    @nn.compact
    def __call__(self, x):
        act = _activation(self.recompute_mish)
        return nn.Dense(self.embed_dim)(act(nn.Dense(2 * self.embed_dim)(x)))


class LNResNetEps(nn.Module):
    """IDQL's published noise predictor (Hansen-Estruch et al. 2023, ``ln_resnet``), with
    EpsNet's call signature (the label and null flag are ignored: it is unconditional).

    The step t (B,) goes through learnable Fourier features (``time_dim``; weights N(0, 0.2))
    and a Dense(c)-Mish-Dense(c) MLP (c = ``cond_dim``); [a_t, s, that] (B, A + S + c) is
    lifted to ``hidden_dim`` and passed through ``num_blocks`` residual blocks x + Dense(h)(
    Mish(Dense(4h)(LayerNorm(Dropout(x))))), then Mish and Dense(A). (B, A). Dropout is active
    only with ``training=True`` (a ``dropout`` rng is then needed)."""

    action_dim: int
    hidden_dim: int = 256
    num_blocks: int = 3
    time_dim: int = 64
    cond_dim: int = 128
    dropout_rate: float = 0.1
    recompute_mish: bool = False

    @nn.compact
    def __call__(self, a_t, t, label, is_null, s, training: bool = False):
        del label, is_null
        act = _activation(self.recompute_mish)
        w = self.param("time_fourier", nn.initializers.normal(0.2), (self.time_dim // 2, 1))
        f = 2.0 * jnp.pi * t.astype(jnp.float32)[:, None] @ w.T
        cond = jnp.concatenate([jnp.cos(f), jnp.sin(f)], axis=-1)
        cond = nn.Dense(self.cond_dim)(act(nn.Dense(self.cond_dim)(cond)))
        x = nn.Dense(self.hidden_dim)(jnp.concatenate([a_t, s, cond], axis=-1))
        for _ in range(self.num_blocks):
            h = nn.Dropout(self.dropout_rate)(x, deterministic=not training)
            h = nn.Dense(4 * self.hidden_dim)(nn.LayerNorm()(h))
            x = x + nn.Dense(self.hidden_dim)(act(h))
        return nn.Dense(self.action_dim)(act(x))


def init_ensemble(module: nn.Module, key: jax.Array, size: int, *example: jax.Array):
    """Initialise ``size`` independent copies of ``module``; params gain a leading axis."""
    return jax.vmap(lambda k: module.init(k, *example)["params"])(jax.random.split(key, size))


def apply_ensemble(module: nn.Module, params, *inputs: jax.Array) -> jax.Array:
    """Apply stacked params (leading axis E) to shared inputs: (..., out) -> (E, ..., out)."""
    return jax.vmap(lambda p: module.apply({"params": p}, *inputs))(params)


def apply_members(module: nn.Module, params, inputs: jax.Array) -> jax.Array:
    """Apply stacked params (E, ...) to per-member inputs (E, B, D) -> (E, B, out): every layer
    is one batched matmul over the E members."""
    return jax.vmap(lambda p, x: module.apply({"params": p}, x))(params, inputs)


# ---- member-batched forward passes, written out --------------------------------------------
# The same maths as ``MLP`` / ``EpsNet`` applied under ``jax.vmap`` over a leading member axis,
# written with one explicit batch axis per matmul. Several seeds' packed members are folded into
# that one axis (seed-major: seeds x members), so S seeds' critic step runs every layer as ONE
# batched matmul over S * members, not a dot with two batch axes (a seed vmap around a member
# vmap), which is what ``agent.make_seed_steps`` needs.

def dense_members(p, x: jax.Array) -> jax.Array:
    """flax ``Dense`` per member: x (E, B, in), p["kernel"] (E, in, out), p["bias"] (E, out)
    -> (E, B, out), as one dot_general batched over E."""
    y = jax.lax.dot_general(x, p["kernel"], (((x.ndim - 1,), (1,)), ((0,), (0,))))
    return y + p["bias"][:, None, :]


def mlp_members(params, x: jax.Array, recompute_mish: bool = False) -> jax.Array:
    """``MLP`` per member: params of ``MLP`` stacked on a leading axis E (Dense_0 .. Dense_L),
    x (E, B, in) -> (E, B, out)."""
    act = _activation(recompute_mish)
    names = sorted(params, key=lambda k: int(k.split("_")[-1]))
    for name in names[:-1]:
        x = act(dense_members(params[name], x))
    return dense_members(params[names[-1]], x)


def fold_members(tree):
    """(S, E, ...) leaves -> (S * E, ...): seeds' members side by side on one axis (a bitcast)."""
    return jax.tree.map(lambda x: x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:]), tree)


def unfold_members(x: jax.Array, num_seeds: int) -> jax.Array:
    """(S * E, ...) -> (S, E, ...), the inverse of ``fold_members``."""
    return x.reshape((num_seeds, x.shape[0] // num_seeds) + x.shape[1:])


def eps_members(params, a_t, t, label, is_null, s, *, embed_dim: int, label_scale: float,
                recompute_mish: bool = False) -> jax.Array:
    """``EpsNet`` per member: params of ``EpsNet`` stacked on a leading axis E, inputs with a
    leading axis E ((E, B, A), (E, B), (E, B), (E, B), (E, B, S)) -> (E, B, A). The 2-member
    step/label embedding block of each member is folded into one batched matmul over E * 2."""
    act = _activation(recompute_mish)
    e = a_t.shape[0]
    sin = jnp.stack([sinusoidal_embedding(t, embed_dim),
                     sinusoidal_embedding(label * label_scale, embed_dim)], axis=1)  # (E, 2, B, e)
    emb = fold_members(params["embed"])
    # _EmbedMLP builds its output Dense first (Dense_0 = out, Dense_1 = in): flax numbers
    # submodules in the order they are constructed
    h = dense_members(emb["Dense_0"], act(dense_members(emb["Dense_1"], fold_members(sin))))
    h = unfold_members(h, e)
    t_emb, y_emb = h[:, 0], h[:, 1]
    null = params["null_embedding"][:, None, :]
    y_emb = jnp.where(is_null[..., None], null, y_emb)
    x = jnp.concatenate([a_t, t_emb, y_emb, s], axis=-1)
    return mlp_members(params["MLP_0"], x, recompute_mish)


def critic_input(s: jax.Array, a: jax.Array) -> jax.Array:
    return jnp.concatenate([s, a], axis=-1)


def stack_trees(trees: Sequence):
    """Concatenate pytrees of stacked params along their leading (ensemble) axis."""
    return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *trees)
