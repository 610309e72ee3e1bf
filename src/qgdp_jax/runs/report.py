"""Tables of finished runs: the Table 1 / Table 3 / Table 4 analogs from run folders.

A run folder is what ``experiments.train`` writes (``summary.json`` with the grid evaluation's
``grid.json`` inside). ``collect`` reads many of them, ``table1`` / ``runtime`` format markdown.
Scores are per seed first (each seed's oracle / held-out pair), then mean ± std over seeds, as
the paper reports them.
"""

from __future__ import annotations

import glob
import json
import os

import numpy as np

from qgdp_jax.config import VARIANTS
from qgdp_jax.util.files import atomic_path

TABLE1_TASKS = tuple(f"{e}-{k}" for k in ("medium", "medium-replay", "medium-expert")
                     for e in ("halfcheetah", "hopper", "walker2d"))
ANTMAZE_TASKS = tuple(f"antmaze-{m}" for m in ("umaze", "umaze-diverse", "medium-play",
                                               "medium-diverse", "large-play", "large-diverse"))
# Table 1's columns per variant, (header, score key): locomotion as the paper's Table 1 and 3;
# AntMaze adds the selected pairs again on 100 fresh episodes per seed (grid.json's "final")
LOCOMOTION_COLUMNS = (("oracle", "oracle"), ("held-out", "held_out"),
                      ("small grid", "small_oracle"))
ANTMAZE_COLUMNS = (("oracle", "oracle"), ("oracle, 100 fresh episodes", "final_oracle"),
                   ("held-out, 100 fresh episodes", "final_held_out"))


def collect(root: str) -> list[dict]:
    """One row per ``summary.json`` under ``root`` (any depth) that has a grid evaluation.

    A summary written before datasets were recorded may have a ``provenance.json`` beside it
    that supplies ``dataset_recipe`` (and says how it was established); the summary itself is
    raw output and stays as it was written."""
    rows = []
    for path in sorted(glob.glob(os.path.join(root, "**", "summary.json"), recursive=True)):
        with open(path) as f:
            s = json.load(f)
        if "grid" not in s:
            continue
        extra = os.path.join(os.path.dirname(path), "provenance.json")
        if "dataset_recipe" not in s and os.path.exists(extra):
            with open(extra) as f:
                prov = json.load(f)
            s = dict(s, **{k: prov[k] for k in ("dataset_recipe", "dataset_sha256") if k in prov})
        rows.append(run_row(s, os.path.dirname(path)))
    return rows


SCORES = {"oracle": ("full_grid", "oracle"), "held_out": ("full_grid", "held_out"),
          "small_oracle": ("small_grid_table3", "oracle"),
          "small_held_out": ("small_grid_table3", "held_out")}


def _seed_values(per_seed: list, grid: str, which: str) -> list[float]:
    return [p[grid][which]["mean"] for p in per_seed
            if p.get(grid) and p[grid].get(which) is not None]


def seed_scores(grid: dict) -> dict:
    """{score key: one value per seed}: the ``SCORES`` selections and, where the grid has a
    ``final`` re-scoring, ``final_oracle`` / ``final_held_out`` (each seed's mean at that pair
    on the fresh episodes; empty lists otherwise)."""
    out = {k: _seed_values(grid["per_seed"], *src) for k, src in SCORES.items()}
    for name in ("oracle", "held_out"):
        out[f"final_{name}"] = list(((grid.get("final") or {}).get(name) or {})
                                    .get("per_seed", []))
    return out


def _stats(vals: list[float]) -> tuple[float, float, int] | None:
    if not vals:
        return None
    return float(np.mean(vals)), float(np.std(vals)), len(vals)


def whole_run_phase_seconds(summary: dict) -> dict:
    """{phase: seconds} over the whole run a ``summary.json`` describes; {} when unknown.

    A resumed run's own ``phase_seconds`` cover only its last process; its rows' dispatch times
    (``dispatch_seconds``) cover all of them; a resumed run whose summary has no
    ``dispatch_seconds`` has no phase times."""
    resumed = summary.get("resumed_from_dispatch") is not None
    return summary.get("dispatch_seconds") or ({} if resumed else summary["phase_seconds"])


def run_row(summary: dict, run_dir: str = "") -> dict:
    """Per-seed selections of one run reduced to mean/std over seeds, plus its timings."""
    g = summary["grid"]
    per = g["per_seed"]
    cfg = summary.get("config", {})
    resumed = summary.get("resumed_from_dispatch") is not None
    phase_s = whole_run_phase_seconds(summary)
    scores = seed_scores(g)
    return dict(
        task=summary["task"], variant=summary["variant"], profile=summary["profile"],
        seeds=summary["seeds"], seed=summary.get("seed"), run_dir=run_dir,
        **{k: _stats(v) for k, v in scores.items()}, seed_scores=scores,
        dataset_sha256=summary.get("dataset_sha256"),
        dataset_recipe=summary.get("dataset_recipe"),
        oracle_pairs=[(p["full_grid"]["oracle"]["q"], p["full_grid"]["oracle"]["guidance"])
                      for p in per],
        behaviour_score=summary.get("behaviour_score"),
        devices=g.get("devices"), device_kind=summary.get("device_kind"),
        eval_device_kind=summary.get("eval_device_kind"),
        critic_s=phase_s.get("critic"), actor_s=phase_s.get("actor"),
        eval_s=summary.get("eval_seconds"), eval_run_s=float(np.sum(g.get("run_s", [0.0]))),
        eval_compile_s=g.get("compile_s"), data_s=summary.get("data_seconds"),
        total_s=None if resumed else summary.get("total_seconds"),
        # a resumed run's wall time is lost with its processes; what it computed is known: the
        # dispatches of every invocation plus the grid evaluation that finished (with the
        # rollouts of seeds it took from an earlier, cut call)
        compute_s=(phase_s["critic"] + phase_s["actor"] + summary["eval_seconds"]
                   + sum(p["run_s"] for p in per if p.get("from_earlier_call"))
                   if {"critic", "actor"} <= phase_s.keys() and "eval_seconds" in summary
                   else None),
        critic_steps=cfg.get("critic_steps"), actor_steps=cfg.get("actor_steps"),
        # how the steps were computed (the same updates either way; older configs lack the keys)
        step_impl=(cfg.get("critic_pass", "packed"), cfg.get("mish_backward", "autodiff"))
        + (("seeds folded",) if cfg.get("seed_batching") == "fold" else ()),
        grid_pairs=len(g["pairs"]), episodes=g["episodes"],
        resumed=resumed)


def _same_score(a: float | None, b: float | None) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and abs(a - b) < 1e-6)


def check_one_recipe(rs: list[dict], who: str) -> None:
    """The runs ``rs`` that record their data's recipe all record the same (ValueError
    naming ``who`` otherwise)."""
    recipes = {json.dumps(r["dataset_recipe"], sort_keys=True) for r in rs
               if r.get("dataset_recipe") is not None}
    if len(recipes) > 1:
        raise ValueError(f"{who} trained on datasets of different recipes (another recipe version, "
                         "stream layout, artefact or seed); report them separately")


def dataset_files(rs: list[dict], where: str) -> dict:
    """{file: behaviour score} over the distinct dataset files the runs ``rs`` trained on.

    The runs must share one data recipe (the generated file's attributes: artefact, seed, stream
    layout; ValueError otherwise); a file is named by its sha256. A summary that predates
    recorded recipes is matched by its behaviour score to a file of the others (ValueError if
    none matches) or, if no run records a file, counts as ``"score:<score>"``."""
    check_one_recipe(rs, f"runs of {where}")
    files = {r.get("dataset_sha256"): r["behaviour_score"] for r in rs
             if r.get("dataset_recipe") is not None}
    for r in rs:
        b = r["behaviour_score"]
        if r.get("dataset_recipe") is not None or any(_same_score(b, x) for x in files.values()):
            continue
        if files:  # an older summary, known by its score, matching no file of the others
            raise ValueError(f"runs of {where} used different datasets (behaviour "
                             f"score {b} matches none of {sorted(files.values())}); "
                             "report them separately")
        files[f"score:{b}"] = b
    return files


def merge_runs(rows: list[dict]) -> list[dict]:
    """One row per (task, variant, profile): the seeds of every run of it pooled (e.g. one
    1-seed run per seed, ``experiments.suite run --seed-runs 0,1,2``), mean ± std over all.

    Runs of one group must have used the same data recipe (the generated file's attributes:
    artefact, seed, stream layout; ValueError otherwise). Files of one recipe built on different
    devices may still differ in float rounding: they are pooled, and ``files`` counts them
    (``behaviour_score`` is then the mean over the files). A summary that predates recorded
    recipes is matched by its behaviour score instead."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["task"], r["variant"], r["profile"]), []).append(r)
    out = []
    for (task, variant, profile), rs in groups.items():
        where = f"{task} {variant} ({profile}): {', '.join(r['run_dir'] for r in rs)}"
        files = dataset_files(rs, where)
        seed_ids = [(r.get("seed"), r["seeds"]) for r in rs]
        if len(set(seed_ids)) < len(seed_ids):
            raise ValueError(f"runs of {where} repeat a seed: {seed_ids}")
        behs = [b for b in files.values() if b is not None]
        pooled = {k: [v for r in rs for v in r["seed_scores"].get(k, [])]
                  for k in rs[0]["seed_scores"]}
        out.append(dict(rs[0], seeds=sum(r["seeds"] for r in rs), runs=len(rs),
                        files=len(files), run_dir=",".join(r["run_dir"] for r in rs),
                        behaviour_score=float(np.mean(behs)) if behs else None,
                        seed_scores=pooled,
                        oracle_pairs=[p for r in rs for p in r["oracle_pairs"]],
                        **{k: _stats(v) for k, v in pooled.items()}))
    return out


def _fmt(x: tuple | None) -> str:
    """mean ± std over seeds; the mean alone for one seed (a std of one value says nothing)."""
    if x is None:
        return "–"
    return f"{x[0]:.1f}" if x[2] == 1 else f"{x[0]:.1f} ± {x[1]:.1f}"


def _task_files(rows: list[dict], task: str) -> dict:
    """``dataset_files`` of every run of ``task`` (both variants): the behaviour column's files."""
    task_runs = [r for r in rows if r["task"] == task]
    return dataset_files(task_runs, f"{task}: {', '.join(r['run_dir'] for r in task_runs)}")


def _paper_pair(paper: dict | None, key: str) -> tuple[float, float] | None:
    """The paper's Table 1 (qGDP-Q, qGDP-GeQ) numbers of row ``key`` (``TASK-v2`` or
    ``locomotion-v2 total``), None if it has none."""
    if not paper or key not in paper:
        return None
    vals, cols = paper[key], paper["columns"]
    return vals[cols.index("qGDP-Q")], vals[cols.index("qGDP-GeQ")]


def _paper_key(task: str) -> str:
    """The paper's Table 1 row of ``task``: D4RL v0 for AntMaze, v2 for locomotion."""
    return f"{task}-v0" if task.startswith("antmaze-") else f"{task}-v2"


def table1(rows: list[dict], paper: dict | None = None,
           tasks: tuple = TABLE1_TASKS, columns: tuple = LOCOMOTION_COLUMNS) -> str:
    """Markdown: per task, behaviour score, per qGDP variant the ``columns`` (default: oracle,
    held-out and the Table 3 small-grid oracle; mean ± std over seeds, seeds in brackets after
    the first), and the paper's Table 1 numbers; ``tasks=ANTMAZE_TASKS,
    columns=ANTMAZE_COLUMNS`` for AntMaze. Runs of one (task, variant) are pooled first
    (``merge_runs``); one profile per table. The behaviour column is the mean over the distinct
    files a task's runs (both variants) trained on (``dataset_files``), marked † when there are
    several; other recipes are refused."""
    merged = merge_runs(rows)
    profiles = {r["profile"] for r in merged}
    if len(profiles) > 1:
        raise ValueError(f"runs of several profiles ({', '.join(sorted(profiles))}) in one table")
    by = {(r["task"], r["variant"]): r for r in merged}
    head = ("| task | behaviour | "
            + "".join(f"qGDP-{v.upper() if v == 'q' else 'GeQ'} {name} | "
                      for v in VARIANTS for name, _ in columns)
            + "paper qGDP-Q | paper qGDP-GeQ |")
    out = [head, "|---" + "|---:" * (1 + len(VARIANTS) * len(columns) + 2) + "|"]
    totals = {v: [] for v in VARIANTS}
    dagger = False
    for t in tasks:
        cells = []
        files = _task_files(rows, t)
        for v in VARIANTS:
            r = by.get((t, v))
            if r is None:
                cells += ["not run"] * len(columns)
                totals[v].append(None)
                continue
            n = f" ({r['seeds']})"
            cells += [_fmt(r.get(key)) + (n if i == 0 else "")
                      for i, (_, key) in enumerate(columns)]
            totals[v].append(r["oracle"][0] if r["oracle"] else None)
        pair = _paper_pair(paper, _paper_key(t))
        pq, pg = (f"{x:.1f}" for x in pair) if pair else ("–", "–")
        behs = [x for x in files.values() if x is not None]
        b = f"{np.mean(behs):.1f}" if behs else "–"
        if len(files) > 1:
            b += " †"
            dagger = True
        out.append(f"| {t} | {b} | " + " | ".join(cells) + f" | {pq} | {pg} |")
    tot = []
    for v in VARIANTS:
        vals = totals[v]
        tot.append(f"{sum(vals):.1f}" if vals and all(x is not None for x in vals) else "–")
    antmaze = all(t.startswith("antmaze-") for t in tasks)
    pair = _paper_pair(paper, "antmaze-v0 total" if antmaze else "locomotion-v2 total")
    ptq, ptg = (f"{x:.1f}" for x in pair) if pair else ("–", "–")
    gap = " |" * (len(columns) - 1)
    out.append(f"| total (oracle) | | {tot[0]} |{gap} {tot[1]} |{gap} {ptq} | {ptg} |")
    if dagger:
        out += ["", "† the runs of this task (its seeds, or its qGDP-Q and qGDP-GeQ runs) "
                    "trained on different files of one recipe (built on different machines; GPU "
                    "builds differ in float rounding); behaviour: the mean over the files."]
    return "\n".join(out)


def runtime(rows: list[dict], paper_rt: dict | None = None) -> str:
    """Markdown: measured ms per critic / actor step (all seeds of a run step together, so per
    seed is that divided by the number of seeds), grid-evaluation seconds, total per run."""
    out = ["| task | variant | seeds | device | critic pass / Mish backward | critic ms/step | "
           "actor ms/step | grid eval s (run + compile) | total s per run | total s per seed |",
           "|---|---|---:|---|---|---:|---:|---:|---:|---:|"]
    footnote = False
    for r in rows:
        if r["critic_s"] is None or not r["critic_steps"]:
            continue  # an older resumed run: no times for the whole run
        c = 1e3 * r["critic_s"] / r["critic_steps"]
        a = 1e3 * r["actor_s"] / r["actor_steps"]
        ev = r.get("eval_device_kind")
        # a summary with eval_device_kind names the training devices apart: null is unknown,
        # not the grid's devices; an older one has only those
        dev = r.get("device_kind") or ("–" if ev else ",".join(r["devices"] or []))
        if ev and ev != dev:  # evaluated elsewhere
            dev += f" (evaluated on {ev})"
        tot, mark = r["total_s"], ""
        if tot is None and r.get("compute_s") is not None:
            tot, mark = r["compute_s"], " ‡"
            footnote = True
        per_run = "– (resumed)" if tot is None else f"{tot:.0f}{mark}"
        per_seed = "–" if tot is None else f"{tot / r['seeds']:.0f}{mark}"
        out.append(f"| {r['task']} | {r['variant']} | {r['seeds']} | {dev} | "
                   f"{' / '.join(r['step_impl'])} | "
                   f"{c:.3f} | {a:.3f} | "
                   f"{r['eval_run_s']:.1f} + {r['eval_compile_s'] or 0:.1f} | {per_run} | "
                   f"{per_seed} |")
    if footnote:
        out += ["", "‡ a run resumed from a checkpoint: its dispatches' times over every "
                    "invocation plus its grid evaluation (dataset builds, each invocation's "
                    "start-up and the work an interrupted invocation did not checkpoint are not "
                    "counted)."]
    if paper_rt and "qGDP" in paper_rt:
        p = paper_rt["qGDP"]
        out += ["", f"Paper (Table 4, qGDP, hardware not stated): critic {p['critic_ms']} ms x "
                    f"{p['critic_steps']:.0e} steps, actor {p['actor_ms']} ms x "
                    f"{p['actor_steps']:.0e}, sampling {p['sampling_s']} s x "
                    f"{p['sampling_calls']} calls, total {p['total_h']} h per task and seed. "
                    "Here the phase times include compilation, and all seeds of a run step "
                    "together (vmap)."]
    return "\n".join(out)


BARS = (("q", "oracle"), ("q", "held_out"), ("geq", "oracle"), ("geq", "held_out"))


def table1_bars(rows: list[dict], paper: dict | None = None,
                tasks: tuple = TABLE1_TASKS) -> dict:
    """What the Table 1 figure draws, as numbers: per task (in ``tasks`` order) the mean and
    std over seeds of each (variant, oracle | held-out) in ``BARS`` (NaN where not run), the
    behaviour score (mean over the task's files, as in ``table1``) and the paper's qGDP-Q /
    -GeQ numbers (NaN without ``paper``). Arrays of shape (len(tasks), len(BARS)) for
    ``mean`` / ``std``, (len(tasks),) for the rest."""
    by = {(r["task"], r["variant"]): r for r in merge_runs(rows)}
    nan = float("nan")
    mean = np.full((len(tasks), len(BARS)), nan)
    std = np.full_like(mean, nan)
    behaviour = np.full(len(tasks), nan)
    paper_q, paper_geq = np.full(len(tasks), nan), np.full(len(tasks), nan)
    for i, t in enumerate(tasks):
        for j, (v, which) in enumerate(BARS):
            stat = by.get((t, v), {}).get(which)
            if stat is not None:
                mean[i, j], std[i, j] = stat[0], stat[1]
        behs = [b for b in _task_files(rows, t).values() if b is not None]
        if behs:
            behaviour[i] = np.mean(behs)
        pair = _paper_pair(paper, _paper_key(t))
        if pair:
            paper_q[i], paper_geq[i] = pair
    return {"tasks": list(tasks), "bars": [f"{v}_{w}" for v, w in BARS], "mean": mean,
            "std": std, "behaviour": behaviour, "paper_q": paper_q, "paper_geq": paper_geq}


def plot_table1(rows: list[dict], path: str, paper: dict | None = None,
                tasks: tuple = TABLE1_TASKS) -> dict:
    """The Table 1 analog as one PNG: per task, bars of qGDP-Q / -GeQ oracle and held-out
    scores (mean over seeds, std as error bars), the behaviour data's score as a black tick and
    the paper's D4RL numbers as hollow markers (another simulator and dataset: a reference, not
    a comparison). Returns ``table1_bars``' numbers, which are what it drew."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = table1_bars(rows, paper, tasks)
    x = np.arange(len(tasks))
    width = 0.2
    colors = ("tab:blue", "lightsteelblue", "tab:orange", "navajowhite")
    fig, ax = plt.subplots(figsize=(12, 4.5))
    for j, name in enumerate(d["bars"]):
        ax.bar(x + (j - 1.5) * width, np.nan_to_num(d["mean"][:, j]), width,
               yerr=np.nan_to_num(d["std"][:, j]), capsize=2, color=colors[j],
               label=name.replace("geq", "qGDP-GeQ").replace("q_", "qGDP-Q ")
               .replace("_", " ").replace("held out", "held-out"))
    ax.hlines(d["behaviour"], x - 2 * width, x + 2 * width, colors="black", label="behaviour data")
    if paper:
        ax.plot(x - width, d["paper_q"], "o", mfc="none", mec="tab:blue",
                label="paper qGDP-Q (D4RL)")
        ax.plot(x + width, d["paper_geq"], "s", mfc="none", mec="tab:orange",
                label="paper qGDP-GeQ (D4RL)")
    ax.set_xticks(x, [t.replace("-", "\n", 1) for t in tasks], fontsize=8)
    ax.set_ylabel("normalized score")
    ax.axhline(0, color="grey", lw=0.5)
    top = np.nanmax(np.concatenate([(d["mean"] + np.nan_to_num(d["std"])).ravel(),
                                    d["behaviour"], d["paper_q"], d["paper_geq"], [1.0]]))
    ax.set_ylim(top=1.3 * top)  # room for the legend above the bars
    ax.set_title("Table 1 analog: mean ± std over seeds", fontsize=10)
    ax.legend(fontsize=7, ncol=4, loc="upper left")
    fig.tight_layout()
    try:
        with atomic_path(path) as tmp:  # a failed write leaves an earlier figure as it was
            fig.savefig(tmp, dpi=100, format="png")
    finally:
        plt.close(fig)
    return d


# ----------------------------------------------------------------------------- baselines

def method_rows(root: str) -> list[dict]:
    """One row per method of every finished run under ``root``: qGDP's variant, a baseline
    (``summary["algo"]``) and each shared-parts baseline of a qGDP run (``summary["shared"]``;
    named ``NAME@VARIANT`` when the run is not qGDP-Q's, so the parts of two parents are never
    pooled as one method's seeds). Row: task, method, profile, seeds' oracle / held-out means,
    settings picked from."""
    out = []
    for path in sorted(glob.glob(os.path.join(root, "**", "summary.json"), recursive=True)):
        with open(path) as f:
            s = json.load(f)
        if "grid" not in s or "task" not in s:
            continue  # an unscored run
        entries = [(s.get("algo") or f"qgdp-{s['variant']}", s["grid"], s)]
        parent = "" if s.get("algo") or s.get("variant") == "q" else f"@{s.get('variant')}"
        entries += [(name + parent, e["grid"], e) for name, e in (s.get("shared") or {}).items()]
        for method, g, e in entries:
            train_s = sum((e.get("dispatch_seconds") or {}).values()) or None
            out.append({"task": s["task"], "method": method, "profile": s["profile"],
                        "settings": g["selection"]["full_grid"]["num_pairs"],
                        "train_s": train_s, "device_kind": s.get("device_kind"),
                        "oracle": _seed_values(g["per_seed"], "full_grid", "oracle"),
                        "held_out": _seed_values(g["per_seed"], "full_grid", "held_out"),
                        "dataset_recipe": s.get("dataset_recipe"),
                        "dataset_sha256": s.get("dataset_sha256"),
                        "run_dir": os.path.dirname(path)})
    return out


# The paper's Table 1 columns of the methods run here (per task, D4RL); IQL, TD3+BC and BC it
# reports only as totals (Table 2).
PAPER_METHOD_COLUMNS = {"qgdp-q": "qGDP-Q", "qgdp-geq": "qGDP-GeQ", "dql": "DQL", "idql": "IDQL",
                        "idql_pub": "IDQL"}


def method_groups(rows: list[dict]) -> dict:
    """{(task, method, profile): pooled} over ``method_rows``: every run's seeds together.
    pooled: oracle / held_out (mean, std, seeds) or None, settings (sorted), train_s (per
    run), devices, data (the sha256 prefixes of the files its runs trained on).

    The methods of one task must have trained on data of one recipe (ValueError otherwise):
    a baseline is only compared with qGDP on the same data."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["task"], r["method"], r["profile"]), []).append(r)
    for task in sorted({r["task"] for r in rows}):
        check_one_recipe([r for r in rows if r["task"] == task], f"the methods of {task}")
    out = {}
    for key, rs in sorted(groups.items()):
        out[key] = {"oracle": _stats([v for r in rs for v in r["oracle"]]),
                    "held_out": _stats([v for r in rs for v in r["held_out"]]),
                    "settings": sorted({r["settings"] for r in rs}),
                    "train_s": [r["train_s"] for r in rs if r["train_s"]],
                    "devices": sorted({r["device_kind"] for r in rs if r["device_kind"]}),
                    "data": sorted({r["dataset_sha256"][:8] for r in rs
                                    if r.get("dataset_sha256")})}
    return out


def _paper_method(paper: dict | None, task: str, method: str) -> float | None:
    col = PAPER_METHOD_COLUMNS.get(method)
    row = (paper or {}).get(_paper_key(task))
    if col is None or row is None or col not in paper["columns"]:
        return None
    return row[paper["columns"].index(col)]


def methods_table(rows: list[dict], paper: dict | None = None) -> str:
    """Markdown: per (task, method) the oracle and held-out score, mean ± std over the seeds of
    every run of it, the seeds, the number of settings each score was picked from, and the
    paper's Table 1 number of that method (D4RL; ``PAPER_METHOD_COLUMNS``) where it has one."""
    out = ["| task | method | settings picked from | seeds | oracle | held-out | "
           "training s per run (compile included) | device | data (sha256) | paper (D4RL) |",
           "|---|---|---:|---:|---|---|---:|---|---|---:|"]
    for (task, method, _), g in method_groups(rows).items():
        secs, n = g["train_s"], (g["oracle"] or (0, 0, 0))[2]
        ref = _paper_method(paper, task, method)
        data = ", ".join(f"`{d}`" for d in g["data"]) or "–"
        out.append(f"| {task} | {method} | {','.join(map(str, g['settings']))} | {n} | "
                   f"{_fmt(g['oracle'])} | {_fmt(g['held_out'])} | "
                   f"{'–' if not secs else ', '.join(f'{x:.0f}' for x in secs)} | "
                   f"{', '.join(g['devices']) or '–'} | {data} | "
                   f"{'–' if ref is None else f'{ref:.1f}'} |")
    return "\n".join(out)


def _gap(a: tuple | None, b: tuple | None) -> tuple[float, float] | None:
    """(mean a - mean b, std a + std b): a gap and the two seed spreads added."""
    if a is None or b is None:
        return None
    return a[0] - b[0], a[1] + b[1]


def _gap_cell(gap: tuple[float, float] | None) -> str:
    return "–" if gap is None else f"{gap[0]:+.1f} ({gap[1]:.1f})"


def verdict(gap: tuple[float, float] | None) -> str:
    """'ahead' / 'behind' where the gap is larger than the two seed spreads added, else
    'within the spread'; '–' without scores."""
    if gap is None:
        return "–"
    d, spread = gap
    return "ahead" if d > spread else "behind" if d < -spread else "within the spread"


def verdicts_table(rows: list[dict]) -> str:
    """Markdown: per task, each qGDP variant against each other method of that task: the gap in
    oracle and in held-out score (qGDP minus the other, means over seeds) beside the two seeds'
    spreads added (std + std), and the verdict on the held-out scores (the fair selection; the
    oracle where a method has none): qGDP ahead or behind by more than that spread, or within
    it. Seeds of each side in brackets."""
    groups = method_groups(rows)
    out = ["| task | qGDP | against | oracle gap (spread) | held-out gap (spread) | "
           "verdict (held-out) |", "|---|---|---|---:|---:|---|"]
    for (task, method, profile), g in groups.items():
        if not method.startswith("qgdp-"):
            continue
        for (t2, other, p2), h in groups.items():
            if (t2, p2) != (task, profile) or other.startswith("qgdp-"):
                continue
            go, gh = _gap(g["oracle"], h["oracle"]), _gap(g["held_out"], h["held_out"])
            seeds = f" ({(g['oracle'] or (0, 0, 0))[2]} vs {(h['oracle'] or (0, 0, 0))[2]})"
            out.append(f"| {task} | {method}{seeds} | {other} | {_gap_cell(go)} | "
                       f"{_gap_cell(gh)} | {verdict(gh if gh is not None else go)} |")
    return "\n".join(out)


def methods_bars(rows: list[dict]) -> dict:
    """What ``plot_methods`` draws: tasks and methods (qGDP's variants first), per (task,
    method) the oracle mean and std over seeds and the held-out mean (NaN where not run)."""
    groups = method_groups(rows)
    tasks = sorted({t for t, _, _ in groups})
    methods = sorted({m for _, m, _ in groups}, key=lambda m: (not m.startswith("qgdp-"), m))
    nan = float("nan")
    mean = np.full((len(tasks), len(methods)), nan)
    std, held = np.full_like(mean, nan), np.full_like(mean, nan)
    for (t, m, _), g in groups.items():
        i, j = tasks.index(t), methods.index(m)
        if g["oracle"]:
            mean[i, j], std[i, j] = g["oracle"][0], g["oracle"][1]
        if g["held_out"]:
            held[i, j] = g["held_out"][0]
    return {"tasks": tasks, "methods": methods, "mean": mean, "std": std, "held_out": held}


def plot_methods(rows: list[dict], path: str) -> dict:
    """Every method per task as one PNG: bars of the oracle score (mean over seeds, std as
    error bars), the held-out score as a black dot on each bar. Returns ``methods_bars``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = methods_bars(rows)
    nt, nm = len(d["tasks"]), len(d["methods"])
    width = 0.8 / max(nm, 1)
    x = np.arange(nt)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.35 * nt * nm + 2.0), 4.0))
    try:
        for j, m in enumerate(d["methods"]):
            xs = x - 0.4 + width * (j + 0.5)
            ax.bar(xs, d["mean"][:, j], width, yerr=d["std"][:, j], capsize=2, label=m,
                   color=plt.cm.tab20(j % 20))  # the default cycle repeats after 10
            ax.plot(xs, d["held_out"][:, j], "k.", markersize=4)
        ax.plot([], [], "k.", label="held-out")
        ax.set_xticks(x)
        ax.set_xticklabels(d["tasks"], rotation=20, ha="right", fontsize=8)
        ax.set_ylabel("normalized score (oracle, mean ± std over seeds)")
        ax.set_title("all methods on the same data and evaluation", fontsize=10)
        # beside the axes, not over the bars (the best scores reach the top)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
        fig.tight_layout()
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=120, format="png")
    finally:
        plt.close(fig)
    return d
