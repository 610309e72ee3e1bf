"""Benchmark: ms per critic-phase step and per actor step at batch 2560, inside a lax.scan of
>= 1000 steps, compile excluded (the first call compiles; the timed calls reuse it).

    python -m experiments.bench [--steps 1000] [--repeats 3] [--seeds 1,3,5,8]
        [--critic-pass packed,split] [--mish-backward autodiff,recompute]
        [--seed-batching vmap,fold] [--trace] [--out docs/results/bench.json]

Besides the full steps it times parts (batch sampling alone, a step on a fixed batch, the
label pass over the dataset) so that it is visible where the time goes. Synthetic data with
walker2d's dims (obs 17, action 6), 1M transitions, device-resident. Beside each time: the
step's kernels and dots in the compiled HLO, its FLOPs and bytes by XLA's cost analysis, and
the achieved TFLOP/s with its share of the card's peak (``PEAKS``; H100 SXM and H200).
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys
import time

from experiments.common import (ArgumentParser, UserError, at_least, choice_list, cli_main,
                                exit_status, int_list, output_file, write_json)

import jax
import numpy as np


WALKER_DIMS = (17, 6)   # the synthetic data's (obs, action) dims: walker2d's


def synthetic_dataset(n: int, obs_dim: int = WALKER_DIMS[0], act_dim: int = WALKER_DIMS[1]):
    """``n`` device-resident random transitions (terminal with probability 0.001), seed 0."""
    from qgdp_jax import make_dataset
    rng = np.random.default_rng(0)
    return make_dataset(rng.normal(size=(n, obs_dim)), rng.uniform(-1, 1, (n, act_dim)),
                        rng.normal(size=n), rng.normal(size=(n, obs_dim)),
                        (rng.uniform(size=n) < 0.001).astype(np.float32))


def _timeit(fn, *args, repeats: int, static=()):
    """AOT-compile (timed apart), then time ``repeats`` runs of the compiled program; ``static``
    are the positions of the static arguments (not passed to the compiled program)."""
    t0 = time.perf_counter()
    exe = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    dyn = [a for i, a in enumerate(args) if i not in static]
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(exe(*dyn))
        runs.append(time.perf_counter() - t0)
    return compile_s, min(runs), runs


def _kernel_profile(run, steps: int, top: int = 12) -> dict | None:
    """Where one run's time goes, kernel by kernel: ``run()`` once under ``jax.profiler``, then
    the trace's complete events summed by (timeline line, name), per step of the scan. On a GPU
    the lines are the device's (streams, XLA ops, modules: a module's one event spans the whole
    scan, so compare within a line); on the CPU, XLA's own host threads. None if no trace was
    written, {"error": ...} if the profiler failed."""
    import collections
    import glob
    import gzip
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        try:  # a profiler that cannot start (e.g. no CUPTI) must not cost the timings
            jax.profiler.start_trace(d)
            try:
                run()
            finally:
                jax.profiler.stop_trace()
        except Exception as e:  # noqa: BLE001 - recorded, not raised
            return {"error": f"{type(e).__name__}: {e}"}
        files = glob.glob(os.path.join(d, "**", "*.trace.json.gz"), recursive=True)
        if not files:
            return None
        with gzip.open(files[0]) as f:
            events = json.load(f)["traceEvents"]
    meta = [e for e in events if e.get("ph") == "M"]
    procs = {e["pid"]: e["args"]["name"] for e in meta if e.get("name") == "process_name"}
    lines = {(e["pid"], e.get("tid")): e["args"]["name"] for e in meta
             if e.get("name") == "thread_name"}
    device = {p for p, name in procs.items() if name.startswith("/device:")}
    keep = ((lambda e: e["pid"] in device) if device else
            (lambda e: lines.get((e["pid"], e.get("tid")), "").startswith("tf_XLA")))
    total, calls = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and keep(e):
            key = (lines.get((e["pid"], e.get("tid")), str(e.get("tid"))), e["name"])
            total[key] += float(e.get("dur", 0.0))
            calls[key] += 1
    out = {"source": "device" if device else "host XLA threads", "steps": steps, "lines": {}}
    for line in sorted({k[0] for k in total}):
        keys = sorted((k for k in total if k[0] == line), key=lambda k: -total[k])
        out["lines"][line] = {
            "us_per_step": sum(total[k] for k in keys) / steps,
            "top": [{"name": k[1], "us_per_step": total[k] / steps,
                     "calls_per_step": calls[k] / steps} for k in keys[:top]]}
    return out


# Peak rates of the cards the benchmark runs on, TFLOP/s dense (no structured sparsity) and
# TB/s. Source: NVIDIA's H100 Tensor Core GPU datasheet, H100 SXM column (FP32 67, TF32 Tensor
# Core 989, BF16 Tensor Core 1,979 TFLOP/s, the tensor-core figures "with sparsity", i.e. twice
# the dense rate; HBM3 3.35 TB/s), and NVIDIA's H200 datasheet (the same FP32 / TF32 / BF16
# figures, HBM3e 4.8 TB/s). jax's default matmul precision runs float32 dots as TF32 on these
# cards, so "tf32" is the peak that applies to the steps as they are.
PEAKS = {
    "H100": {"fp32_tflops": 67.0, "tf32_tflops": 494.5, "bf16_tflops": 989.5, "hbm_tbps": 3.35},
    "H200": {"fp32_tflops": 67.0, "tf32_tflops": 494.5, "bf16_tflops": 989.5, "hbm_tbps": 4.8},
}


def card_peaks(device_kind: str) -> dict | None:
    """The PEAKS entry of a device kind (e.g. "NVIDIA H100 80GB HBM3"), None for other devices.
    (An H100 PCIe or NVL card has lower peaks; kinds naming them get none.)"""
    if "PCIe" in device_kind or "NVL" in device_kind:
        return None
    for name, peaks in PEAKS.items():
        if name in device_kind:
            return dict(peaks, card=name)
    return None


def _kernel_counts(jitted, *args) -> dict:
    """Rough launch count of one compiled program: fusions and library calls (gemms) in its
    optimized HLO, and its dot ops (``dots``; ``dot_batch_axes``: how many of them have 0, 1, 2
    batch axes). A step that is launch-bound costs about (count x launch overhead). Also XLA's
    cost analysis, which counts a while loop's body once, so for a scan of steps it estimates
    one step: GFLOP and GB read + written of the compiled program (``step_gflop``,
    ``step_gbytes``; a GPU's count leaves out its library gemm calls) and of the program as
    lowered, before any backend pass (``step_gflop_hlo``, ``step_gbytes_hlo``: every dot
    counted on every backend, bytes as if nothing were fused, so an upper bound)."""
    import re
    lowered = jitted.lower(*args)
    compiled = lowered.compile()
    text = compiled.as_text() or ""
    dots = [line for line in text.splitlines() if re.search(r"\bdot\(", line)]
    axes = {}
    for line in dots:
        m = re.search(r"lhs_batch_dims=\{([\d,]*)\}", line)
        n = len(m.group(1).split(",")) if m and m.group(1) else 0
        axes[str(n)] = axes.get(str(n), 0) + 1
    out = {"fusions": text.count(" fusion("),
           "gemm_calls": text.count("custom_call_target=\"__cublas"),
           "while_loops": text.count(" while("), "dots": len(dots),
           "dot_batch_axes": dict(sorted(axes.items()))}
    for tag, stage in (("", compiled), ("_hlo", lowered)):
        try:
            ca = stage.cost_analysis()
            ca = ca[0] if isinstance(ca, (list, tuple)) else ca
            out[f"step_gflop{tag}"] = ca["flops"] / 1e9
            out[f"step_gbytes{tag}"] = ca["bytes accessed"] / 1e9
        except Exception:  # not every backend reports a cost analysis
            pass
    return out


def _floor(res: dict, peaks: dict | None) -> None:
    """Achieved rates beside the step times: TFLOP/s from the lowered program's FLOPs per step
    (``step_gflop_hlo`` / ms), and with known ``peaks`` their share of the card's TF32, BF16 and
    FP32 peaks and the compiled program's GB per step against its memory bandwidth (the share
    the step would need if it moved those bytes at the peak rate)."""
    for phase in ("critic", "actor"):
        hlo, ms = res.get(f"{phase}_hlo", {}), res.get(f"{phase}_step_ms")
        if not ms or "step_gflop_hlo" not in hlo:
            continue
        tflops = hlo["step_gflop_hlo"] / ms  # GFLOP / ms = TFLOP/s
        f = {"tflops": tflops}
        if peaks:
            f.update({f"share_of_{k.replace('_tflops', '')}_peak": tflops / v
                      for k, v in peaks.items() if k.endswith("_tflops")})
            if "step_gbytes" in hlo:  # GB / (TB/s) = ms at peak bandwidth
                f["ms_at_peak_bandwidth"] = hlo["step_gbytes"] / peaks["hbm_tbps"]
        res[f"{phase}_floor"] = f


def _finish(res, cfg, record, name):
    _floor(res, record.get("peaks"))
    res["projected_paper_profile_s"] = (res["critic_step_ms"] * cfg.critic_steps
                                        + res["actor_step_ms"] * cfg.actor_steps) / 1e3
    record["results"][name] = res
    print(json.dumps({name: res}), flush=True)


def _name(cfg, n_seeds=1) -> str:
    """Record key; the default settings (packed, autodiff) keep the older records' names."""
    return (f"{cfg.variant}_unroll{cfg.scan_unroll}"
            + ("" if cfg.critic_pass == "packed" else f"_{cfg.critic_pass}")
            + ("" if cfg.mish_backward == "autodiff" else f"_{cfg.mish_backward}")
            + (f"_seeds{n_seeds}" if n_seeds > 1 else "")
            + ("_fold" if n_seeds > 1 and cfg.seed_batching == "fold" else ""))


def _settings(cfg) -> dict:
    """The timed configuration's settings, at the head of its record."""
    return {"num_quantiles": cfg.num_quantiles, "scan_unroll": cfg.scan_unroll,
            "critic_pass": cfg.critic_pass, "mish_backward": cfg.mish_backward,
            "seed_batching": cfg.seed_batching}


def _bench_seeds(args, ds, obs_dim, act_dim, cfg, n_seeds, record) -> None:
    """The full critic-phase and actor steps of ``n_seeds`` seeds in one program (vmapped or
    folded, ``cfg.seed_batching``): the very phase functions ``training.train_seeds`` runs
    (``training.phase_fns``), so the benchmark times what a run does. ms per step and per
    seed-step, into ``record``."""
    from qgdp_jax.runs.training import phase_fns
    fns = phase_fns(cfg, obs_dim, act_dim)
    seed_keys = jax.random.split(jax.random.key(0), n_seeds)
    state = fns.init(seed_keys)
    keys = jax.random.split(jax.random.key(1), n_seeds)
    steps = args.steps
    res = dict(_settings(cfg), seeds=n_seeds)
    critic = fns.critic
    c_s, best, _ = _timeit(critic, state, ds, keys, steps, repeats=args.repeats, static=(3,))
    res.update(critic_step_ms=1e3 * best / steps, critic_compile_s=c_s,
               critic_hlo=_kernel_counts(critic, state, ds, keys, steps))
    if args.trace:
        res["critic_kernels"] = _kernel_profile(
            lambda: jax.block_until_ready(critic(state, ds, keys, steps)), steps)
    counts = fns.labels(state, ds)
    actor = fns.actor
    c_s, best, _ = _timeit(actor, state, ds, counts, keys, steps, repeats=args.repeats,
                           static=(4,))
    res.update(actor_step_ms=1e3 * best / steps, actor_compile_s=c_s,
               actor_hlo=_kernel_counts(actor, state, ds, counts, keys, steps))
    if args.trace:
        res["actor_kernels"] = _kernel_profile(
            lambda: jax.block_until_ready(actor(state, ds, counts, keys, steps)), steps)
    res["critic_ms_per_seed_step"] = res["critic_step_ms"] / n_seeds
    res["actor_ms_per_seed_step"] = res["actor_step_ms"] / n_seeds
    _finish(res, cfg, record, _name(cfg, n_seeds))


@cli_main
def main(argv=None):
    """The benchmark's record (2 on bad input: one line on stderr, nothing run or written)."""
    p = ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=1000,
                   help="steps per scan (>= 1000 for the record)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batch", type=int, default=2560)
    p.add_argument("--transitions", type=int, default=1_000_000)
    p.add_argument("--variants", default="q,geq")
    p.add_argument("--unroll", default="1", help="comma-separated scan_unroll values to time")
    p.add_argument("--precision", default=None,
                   help="jax_default_matmul_precision (e.g. highest, tensorfloat32); "
                        "default: jax's")
    p.add_argument("--no-parts", action="store_true", help="only the full steps")
    p.add_argument("--seeds", default="1",
                   help="comma-separated seed counts: 1 times the one-seed steps (and parts), "
                        ">1 the full steps vmapped over that many seeds, as the training driver "
                        "runs them")
    p.add_argument("--critic-pass", default="packed",
                   help="comma-separated QGDPConfig.critic_pass values to time (packed, split)")
    p.add_argument("--mish-backward", default="autodiff",
                   help="comma-separated QGDPConfig.mish_backward values to time "
                        "(autodiff, recompute)")
    p.add_argument("--seed-batching", default="vmap",
                   help="comma-separated QGDPConfig.seed_batching values to time for seed "
                        "counts > 1 (vmap, fold)")
    p.add_argument("--trace", action="store_true",
                   help="also profile one run of each vmapped-seeds scan (jax.profiler) and "
                        "record its kernels' time per step (critic_kernels, actor_kernels)")
    p.add_argument("--out", default=None, help="write the JSON record here")
    args = p.parse_args(argv)

    from qgdp_jax import QGDPConfig, make_agent
    from qgdp_jax.agent import ActorBatch
    from qgdp_jax.config import VARIANTS
    from qgdp_jax.data import sample_batch

    # every flag and configuration to time checked first, so a bad value fails before anything
    # is built or run
    at_least(args.steps, 1, "--steps")
    at_least(args.repeats, 1, "--repeats")
    at_least(args.batch, 1, "--batch")
    at_least(args.transitions, 1, "--transitions")
    seed_counts = int_list(args.seeds, "--seeds", minimum=1)
    if args.out:
        output_file(args.out, "--out")
    cfgs = [QGDPConfig(variant=v, batch_size=args.batch, scan_unroll=u, critic_pass=cp,
                       mish_backward=mb)
            for v in choice_list(args.variants, "--variants", VARIANTS)
            for u in int_list(args.unroll, "--unroll", minimum=1)
            for cp in args.critic_pass.split(",") for mb in args.mish_backward.split(",")]
    batchings = [cfg.replace(seed_batching=sb) for sb in args.seed_batching.split(",")
                 for cfg in cfgs]
    if args.precision:
        try:  # last, as it sets jax's state; jax names the values it accepts
            jax.config.update("jax_default_matmul_precision", args.precision)
        except ValueError as e:
            raise UserError(f"--precision {args.precision!r}: {e}") from None

    (obs_dim, act_dim), n = WALKER_DIMS, args.transitions
    ds = synthetic_dataset(n)
    dev = jax.devices()[0]
    record = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "device": getattr(dev, "device_kind", str(dev)), "platform": dev.platform,
        "jax": jax.__version__, "python": platform.python_version(),
        "batch_size": args.batch, "steps_per_scan": args.steps, "repeats": args.repeats,
        "transitions": n, "obs_dim": obs_dim, "action_dim": act_dim, "results": {},
        "matmul_precision": args.precision or "jax default",
        # XLA's flags change what is compiled (e.g. --xla_gpu_deterministic_ops), so the record
        # names them, as grid.json does
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "command": "python -m experiments.bench " + " ".join(argv or os.sys.argv[1:]),
        "peaks": card_peaks(getattr(dev, "device_kind", "")),
    }
    one_seed = 1 in seed_counts  # else only several-seed counts were asked for
    for cfg in (cfgs if one_seed else []):
        agent = make_agent(cfg, obs_dim, act_dim)
        state = agent.init(jax.random.key(0))
        key = jax.random.key(1)
        steps = args.steps
        res = _settings(cfg)

        # the dataset is an argument, not a closed-over constant (as in the training driver)
        critic = jax.jit(agent.critic_scan, static_argnums=3)
        c_s, best, runs = _timeit(critic, state, ds, key, steps, repeats=args.repeats, static=(3,))
        res["critic_step_ms"] = 1e3 * best / steps
        res["critic_compile_s"] = c_s
        res["critic_hlo"] = _kernel_counts(critic, state, ds, key, steps)

        batch = sample_batch(jax.random.key(2), ds, args.batch)
        labels = jax.jit(agent.label_counts)
        counts = labels(state, ds)
        if args.no_parts:
            actor = jax.jit(agent.actor_scan, static_argnums=4)
            c_s, best, _ = _timeit(actor, state, ds, counts, key, steps, repeats=args.repeats,
                                 static=(4,))
            res["actor_hlo"] = _kernel_counts(actor, state, ds, counts, key, steps)
            res.update(actor_step_ms=1e3 * best / steps, actor_compile_s=c_s)
            _finish(res, cfg, record, _name(cfg))
            continue

        def fixed_critic(s):
            return jax.lax.scan(lambda st, _: agent.critic_step(st, batch), s, None, length=steps)

        _, best, _ = _timeit(jax.jit(fixed_critic), state, repeats=args.repeats)
        res["critic_step_fixed_batch_ms"] = 1e3 * best / steps

        def sampling_only(k):
            def body(acc, kk):
                b = sample_batch(kk, ds, args.batch)
                return acc + b.rewards.sum() + b.observations[0, 0], None
            return jax.lax.scan(body, 0.0, jax.random.split(k, steps))[0]

        _, best, _ = _timeit(jax.jit(sampling_only), key, repeats=args.repeats)
        res["batch_sampling_ms"] = 1e3 * best / steps

        _, best, _ = _timeit(labels, state, ds, repeats=args.repeats)
        res["label_pass_s"] = best
        actor = jax.jit(agent.actor_scan, static_argnums=4)
        c_s, best, _ = _timeit(actor, state, ds, counts, key, steps, repeats=args.repeats,
                                 static=(4,))
        res["actor_hlo"] = _kernel_counts(actor, state, ds, counts, key, steps)
        res["actor_step_ms"] = 1e3 * best / steps
        res["actor_compile_s"] = c_s

        ab = ActorBatch(batch.observations, batch.actions, counts[: args.batch])

        def fixed_actor(s, k):
            return jax.lax.scan(lambda st, kk: agent.actor_step(st, ab, kk), s,
                                jax.random.split(k, steps))

        _, best, _ = _timeit(jax.jit(fixed_actor), state, key, repeats=args.repeats)
        res["actor_step_fixed_batch_ms"] = 1e3 * best / steps
        _finish(res, cfg, record, _name(cfg))
    for cfg in batchings:
        for n_seeds in [k for k in seed_counts if k > 1]:
            _bench_seeds(args, ds, obs_dim, act_dim, cfg, n_seeds, record)
    if args.out:
        write_json(args.out, record)
    return record


if __name__ == "__main__":
    sys.exit(exit_status(main()))
