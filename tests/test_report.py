"""Pooling of runs into the Table 1 analog (qgdp_jax.runs.report.merge_runs / table1)."""
import numpy as np
import pytest

from qgdp_jax.runs import report


RECIPE = {"task": "hopper-medium-replay", "seed": 0, "num_envs": 128, "artefact_sha256": "f" * 64,
          "episode_length": 1000, "generator_version": 2}


def _summary(task, seed, seeds, oracles, held, *, profile="paper", sha="a" * 64, beh=8.2,
             recipe=RECIPE, variant="q"):
    sel = lambda m: {"q": 0.9, "guidance": 1.0, "mean": m, "std": 1.0, "episodes": 10}
    per = [{"seed_index": i,
            "full_grid": {"oracle": sel(o), "held_out": dict(sel(h), select_mean=o)},
            "small_grid_table3": {"oracle": sel(o - 1.0), "held_out": dict(sel(h - 1.0),
                                                                            select_mean=o)}}
           for i, (o, h) in enumerate(zip(oracles, held))]
    s = {"task": task, "variant": variant, "profile": profile, "seeds": seeds, "seed": seed,
         "behaviour_score": beh, "phase_seconds": {"critic": 200.0, "actor": 80.0},
         "config": {"critic_steps": 400_000, "actor_steps": 400_000}, "total_seconds": 300.0,
         "eval_seconds": 30.0, "device_kind": "1x NVIDIA H100 80GB HBM3",
         "grid": {"per_seed": per, "pairs": [0] * 70, "episodes": 10, "run_s": [13.0],
                  "compile_s": 14.0}}
    if sha is not None:
        s["dataset_sha256"] = sha
    if recipe is not None:
        s["dataset_recipe"] = recipe
    return s


def test_one_seed_runs_pool_into_one_row():
    rows = [report.run_row(_summary("hopper-medium-replay", s, 1, [o], [h]), f"r{s}")
            for s, o, h in ((0, 25.0, 23.0), (1, 31.0, 20.0), (2, 16.0, 11.0))]
    row, = report.merge_runs(rows)
    assert row["seeds"] == 3 and row["runs"] == 3
    assert row["oracle"] == pytest.approx((24.0, np.std([25.0, 31.0, 16.0]), 3))
    assert row["held_out"] == pytest.approx((18.0, np.std([23.0, 20.0, 11.0]), 3))
    assert row["small_oracle"][0] == pytest.approx(23.0)
    text = report.table1(rows)
    line = next(l for l in text.splitlines() if l.startswith("| hopper-medium-replay |"))
    assert "| 8.2 | 24.0 ± 6.2 (3) | 18.0 ± 5.1 |" in line
    # a vmapped 2-seed run and a 1-seed run of the same task pool to 3 seeds as well
    mixed = [report.run_row(_summary("hopper-medium", 0, 2, [10.0, 20.0], [9.0, 19.0])),
             report.run_row(_summary("hopper-medium", 5, 1, [30.0], [29.0]))]
    row, = report.merge_runs(mixed)
    assert row["seeds"] == 3 and row["oracle"][0] == pytest.approx(20.0)


def test_pooling_refuses_runs_on_different_data_or_profiles():
    a = report.run_row(_summary("hopper-medium", 0, 1, [25.0], [23.0]))
    # another file of the same recipe (built on another card: float rounding): pooled, and the
    # table says so; behaviour is the mean over the two files
    b = report.run_row(_summary("hopper-medium", 1, 1, [31.0], [20.0], sha="b" * 64, beh=8.4))
    row, = report.merge_runs([a, b])
    assert row["files"] == 2 and row["behaviour_score"] == pytest.approx(8.3)
    assert "| hopper-medium | 8.3 † | 28.0 ± 3.0 (2) |" in report.table1([a, b])
    assert "† the runs of this task" in report.table1([a, b])
    assert "†" not in report.table1([a])
    # another recipe (say the CPU's 100-stream layout of a 1M set): refused
    c = report.run_row(_summary("hopper-medium", 2, 1, [31.0], [20.0], sha="c" * 64,
                                recipe=dict(RECIPE, num_envs=100)))
    with pytest.raises(ValueError, match="different recipes"):
        report.merge_runs([a, c])
    # a summary without a recipe (older runs) pools only with a file of its behaviour score
    old = report.run_row(_summary("hopper-medium", 3, 1, [20.0], [20.0], sha=None, recipe=None))
    row, = report.merge_runs([a, old])
    assert row["files"] == 1 and row["seeds"] == 2
    old2 = report.run_row(_summary("hopper-medium", 3, 1, [20.0], [20.0], sha=None, recipe=None,
                                   beh=8.1))
    with pytest.raises(ValueError, match="different datasets"):
        report.merge_runs([a, old2])
    # the GeQ row of a task on another file of the recipe: the behaviour column is the mean
    # over both variants' files, marked; on the Q row's own file: unmarked
    g = report.run_row(_summary("hopper-medium", 0, 1, [40.0], [39.0], sha="d" * 64, beh=8.6,
                                variant="geq"))
    line = next(l for l in report.table1([a, g]).splitlines() if l.startswith("| hopper-medium |"))
    assert line.startswith("| hopper-medium | 8.4 † | 25.0 (1) |") and "| 40.0 (1) |" in line
    g_same = report.run_row(_summary("hopper-medium", 0, 1, [40.0], [39.0], variant="geq"))
    assert "| hopper-medium | 8.2 | 25.0 (1) |" in report.table1([a, g_same])
    g_other = report.run_row(_summary("hopper-medium", 0, 1, [40.0], [39.0], sha="c" * 64,
                                      recipe=dict(RECIPE, num_envs=100), variant="geq"))
    with pytest.raises(ValueError, match="different recipes"):
        report.table1([a, g_other])
    # an older Q summary (no recipe, known by its score) beside a GeQ file of that score: one file
    old_q = report.run_row(_summary("hopper-medium", 3, 1, [20.0], [20.0], sha=None, recipe=None))
    assert "| hopper-medium | 8.2 | 20.0 (1) |" in report.table1([old_q, g_same])
    e = report.run_row(_summary("hopper-medium", 1, 1, [31.0], [20.0], profile="cpu"))
    with pytest.raises(ValueError, match="several profiles"):
        report.table1([a, e])
    with pytest.raises(ValueError, match="repeat a seed"):
        report.merge_runs([a, dict(a, run_dir="copy")])


def test_runtime_times_a_resumed_run_by_its_dispatches():
    """A run resumed across processes: its phase_seconds cover the last process only, so the
    runtime table uses the summed dispatch times, shows their sum plus the grid evaluation as
    the total (marked ‡), and skips older resumed runs that lack them."""
    fresh = _summary("hopper-medium-replay", 0, 1, [25.0], [23.0])
    resumed = dict(_summary("hopper-medium", 0, 3, [1.0, 2.0, 3.0], [1.0, 2.0, 3.0]),
                   resumed_from_dispatch=120, phase_seconds={"critic": 90.0, "actor": 100.0},
                   dispatch_seconds={"critic": 416.0, "actor": 108.0})
    resumed["config"] = dict(resumed["config"], critic_pass="split", mish_backward="recompute")
    older = dict(_summary("walker2d-medium", 0, 1, [5.0], [5.0]), resumed_from_dispatch=50)
    text = report.runtime([report.run_row(s) for s in (fresh, resumed, older)])
    lines = {l.split(" | ")[0][2:]: l for l in text.splitlines()[2:]}
    # a config without the step keys predates them: the packed pass and autodiff Mish
    assert "| packed / autodiff | 0.500 | 0.200 | 13.0 + 14.0 | 300 | 300 |" \
        in lines["hopper-medium-replay"]
    # 416 s / 4e5 steps = 1.040 ms, 108 s / 4e5 = 0.270 ms; total 416 + 108 + 30 s of grid
    # evaluation = 554 s, 185 per seed
    assert ("| 3 | 1x NVIDIA H100 80GB HBM3 | split / recompute | 1.040 | 0.270 | 13.0 + 14.0 | "
            "554 ‡ | 185 ‡ |") in lines["hopper-medium"]
    assert "‡ a run resumed" in text
    assert "‡" not in report.runtime([report.run_row(fresh)])
    # a seed whose grid rollout came from an earlier (cut) call adds its rollout time
    carried = dict(resumed, grid=dict(resumed["grid"], per_seed=[
        dict(p, run_s=6.0, from_earlier_call=i == 0)
        for i, p in enumerate(resumed["grid"]["per_seed"])]))
    assert "| 560 ‡ | 187 ‡ |" in report.runtime([report.run_row(carried)])
    # without a finished grid evaluation's time nothing is summed
    no_eval = {k: v for k, v in resumed.items() if k != "eval_seconds"}
    assert "– (resumed) | – |" in report.runtime([report.run_row(no_eval)])
    assert "walker2d-medium" not in lines
    # trained on a GPU, its grid evaluated on a CPU (a run finished from its checkpoint): the
    # card column says both; evaluated where it trained, the card alone
    elsewhere = dict(fresh, eval_device_kind="1x cpu")
    assert ("| 1 | 1x NVIDIA H100 80GB HBM3 (evaluated on 1x cpu) | packed / autodiff |"
            in report.runtime([report.run_row(elsewhere)]))
    same = dict(fresh, eval_device_kind=fresh["device_kind"])
    assert "| 1 | 1x NVIDIA H100 80GB HBM3 | packed" in report.runtime([report.run_row(same)])
    # an older run resumed with the new code: where it trained is unknown, not the grid's devices
    unknown = dict(elsewhere, device_kind=None, grid=dict(fresh["grid"], devices=["cuda:0"]))
    assert "| 1 | – (evaluated on 1x cpu) | packed" in report.runtime([report.run_row(unknown)])


def test_a_provenance_file_supplies_the_recipe_of_an_older_summary(tmp_path):
    """collect() takes dataset_recipe from provenance.json beside a summary that predates the
    record: the older run then pools with a recorded run of that recipe as a second file (†)
    instead of being refused for its different behaviour score."""
    import json
    import os
    old = _summary("hopper-medium-replay", 0, 1, [25.0], [23.0], sha=None, recipe=None,
                   beh=8.2177)
    new = _summary("hopper-medium-replay", 1, 2, [18.0, 30.0], [17.0, 32.0], beh=8.2237)
    for name, s in (("a", old), ("b", new)):
        os.makedirs(tmp_path / name)
        json.dump(s, open(tmp_path / name / "summary.json", "w"))
    with pytest.raises(ValueError, match="matches none"):
        report.merge_runs(report.collect(str(tmp_path)))
    json.dump({"dataset_recipe": RECIPE, "dataset_sha256": None, "how": "same generator"},
              open(tmp_path / "a" / "provenance.json", "w"))
    rows = report.collect(str(tmp_path))
    assert json.load(open(tmp_path / "a" / "summary.json")) == old  # raw file untouched
    row, = report.merge_runs(rows)
    assert row["seeds"] == 3 and row["files"] == 2
    assert row["behaviour_score"] == pytest.approx((8.2177 + 8.2237) / 2)
    assert row["oracle"] == pytest.approx((np.mean([25.0, 18.0, 30.0]),
                                           np.std([25.0, 18.0, 30.0]), 3))
    assert "8.2 †" in report.table1(rows)


def test_table1_figure_draws_the_pooled_scores(tmp_path):
    """plot_table1 draws per task the pooled mean ± std of each (variant, oracle / held-out),
    the behaviour score and the paper's numbers; tasks or variants not run stay empty (NaN)."""
    rows = [report.run_row(_summary("hopper-medium-replay", s, 1, [o], [h]), f"r{s}")
            for s, o, h in ((0, 25.0, 23.0), (1, 31.0, 20.0))]
    rows.append(report.run_row(_summary("hopper-medium-replay", 0, 1, [40.0], [35.0],
                                        variant="geq")))
    paper = {"columns": ["qGDP-Q", "qGDP-GeQ"], "hopper-medium-replay-v2": [97.8, 98.2]}
    tasks = ("hopper-medium", "hopper-medium-replay")
    out = tmp_path / "t1.png"
    d = report.plot_table1(rows, str(out), paper, tasks=tasks)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and not (tmp_path / "t1.png.tmp").exists()
    assert d["bars"] == ["q_oracle", "q_held_out", "geq_oracle", "geq_held_out"]
    assert np.isnan(d["mean"][0]).all() and np.isnan(d["behaviour"][0])  # not run
    np.testing.assert_allclose(d["mean"][1], [28.0, 21.5, 40.0, 35.0])
    np.testing.assert_allclose(d["std"][1], [3.0, 1.5, 0.0, 0.0])
    assert d["behaviour"][1] == pytest.approx(8.2)
    assert (d["paper_q"][1], d["paper_geq"][1]) == (97.8, 98.2) and np.isnan(d["paper_q"][0])
    # the same numbers as the table's row
    line = next(l for l in report.table1(rows, paper, tasks).splitlines()
                if l.startswith("| hopper-medium-replay |"))
    assert "| 28.0 ± 3.0 (2) | 21.5 ± 1.5 |" in line and "| 40.0 (1) | 35.0 |" in line


def _antmaze_summary(seed, oracles, finals, variant="q"):
    s = _summary("antmaze-umaze", seed, len(oracles), oracles, oracles, variant=variant, beh=12.0,
                 recipe={"task": "antmaze-umaze", "seed": 0, "generator_version": 1})
    s["grid"]["final"] = {"oracle": {"q": 0.9, "guidance": 1.0, "episodes": 100,
                                     "per_seed": list(finals[0])},
                          "held_out": {"q": 0.9, "guidance": 1.0, "episodes": 100,
                                       "per_seed": list(finals[1])}}
    s["grid"]["selection"] = {"full_grid": {"num_pairs": 70}}
    return s


def test_antmaze_table_adds_the_fresh_episode_scores_and_the_papers_v0_rows(tmp_path):
    import json
    from experiments import suite
    rows = [report.run_row(_antmaze_summary(0, [90.0, 80.0], ([85.0, 75.0], [70.0, 60.0])), "a"),
            report.run_row(_antmaze_summary(0, [50.0], ([40.0], [30.0]), "geq"), "b")]
    paper = {"columns": ["qGDP-Q", "qGDP-GeQ"], "antmaze-umaze-v0": [99.4, 98.6],
             "antmaze-v0 total": [452.7, 443.6]}
    text = report.table1(rows, paper, report.ANTMAZE_TASKS, report.ANTMAZE_COLUMNS)
    lines = text.splitlines()
    assert "qGDP-Q oracle, 100 fresh episodes | qGDP-Q held-out, 100 fresh episodes" in lines[0]
    assert lines[0].count("|") == lines[1].count("|")
    row = next(l for l in lines if l.startswith("| antmaze-umaze |"))
    assert row == ("| antmaze-umaze | 12.0 | 85.0 ± 5.0 (2) | 80.0 ± 5.0 | 65.0 ± 5.0 | "
                   "50.0 (1) | 40.0 | 30.0 | 99.4 | 98.6 |")
    assert next(l for l in lines if l.startswith("| antmaze-umaze-diverse |")).count("not run") == 6
    assert lines[-1] == "| total (oracle) | | – | | | – | | | 452.7 | 443.6 |"
    # suite report: AntMaze runs get their own table and figure, no locomotion table
    for name, s in (("q", _antmaze_summary(0, [90.0], ([85.0], [70.0]))),
                    ("geq", _antmaze_summary(0, [50.0], ([40.0], [30.0]), "geq"))):
        (tmp_path / name).mkdir()
        (tmp_path / name / "summary.json").write_text(json.dumps(s))
    pfile = tmp_path / "paper.json"
    pfile.write_text(json.dumps({"table1_diffusion_methods": paper}))
    out = tmp_path / "t.md"
    assert suite.main(["report", "--root", str(tmp_path), "--out", str(out),
                       "--paper", str(pfile)]) == 0
    md = out.read_text()
    assert "## Table 1 analog, AntMaze" in md and "## Table 1 analog (" not in md
    assert "| antmaze-umaze | 12.0 | 90.0 (1) | 85.0 | 70.0 | 50.0 (1) | 40.0 | 30.0 |" in md
    assert (tmp_path / "t_antmaze.png").read_bytes()[:4] == b"\x89PNG"
    assert not (tmp_path / "t.png").exists()


def test_suite_report_adds_the_baselines_table_verdicts_and_figure(tmp_path):
    import json
    from experiments import suite
    q = _summary("hopper-medium", 0, 2, [50.0, 60.0], [40.0, 50.0])
    iql = dict(_summary("hopper-medium", 0, 2, [30.0, 32.0], [29.0, 31.0], variant="iql"),
               algo="iql")
    for name, s in (("q", q), ("iql", iql)):
        s["grid"]["selection"] = {"full_grid": {"num_pairs": 70 if name == "q" else 1}}
        (tmp_path / name).mkdir()
        (tmp_path / name / "summary.json").write_text(json.dumps(s))
    pfile = tmp_path / "paper.json"
    pfile.write_text(json.dumps({"table1_diffusion_methods": {
        "columns": ["DQL", "qGDP-Q", "qGDP-GeQ"], "hopper-medium-v2": [90.5, 98.6, 97.2]}}))
    out = tmp_path / "t.md"
    assert suite.main(["report", "--root", str(tmp_path), "--out", str(out),
                       "--paper", str(pfile)]) == 0
    md = out.read_text()
    assert "| hopper-medium | qgdp-q | 70 | 2 | 55.0 ± 5.0 | 45.0 ± 5.0 |" in md
    assert "| hopper-medium | iql | 1 | 2 | 31.0 ± 1.0 | 30.0 ± 1.0 |" in md
    # held-out gap 45 - 30 = 15 against the spread 5 + 1
    assert ("| hopper-medium | qgdp-q (2 vs 2) | iql | +24.0 (6.0) | +15.0 (6.0) | ahead |"
            in md)
    assert "![all methods](t_methods.png)" in md
    assert (tmp_path / "t_methods.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "t.png").exists() and not (tmp_path / "t_antmaze.png").exists()


def test_shared_parts_of_a_geq_run_are_not_pooled_with_qgdp_qs(tmp_path):
    """A shared-parts baseline is named by its parent run: diffusion_bc from the qGDP-Q run
    and from a qGDP-GeQ run are two methods (``diffusion_bc``, ``diffusion_bc@geq``), each with
    its own parent's seeds, not one method of four seeds."""
    import json
    for variant, scores in (("q", [50.0, 60.0]), ("geq", [10.0, 20.0])):
        s = _summary("hopper-medium", 0, 2, [70.0, 80.0], [70.0, 80.0], variant=variant)
        s["grid"]["selection"] = {"full_grid": {"num_pairs": 70}}
        shared = _summary("hopper-medium", 0, 2, scores, scores)["grid"]
        shared["selection"] = {"full_grid": {"num_pairs": 1}}
        s["shared"] = {"diffusion_bc": {"grid": shared}}
        (tmp_path / variant).mkdir()
        (tmp_path / variant / "summary.json").write_text(json.dumps(s))
    rows = report.method_rows(str(tmp_path))
    assert sorted(r["method"] for r in rows) == ["diffusion_bc", "diffusion_bc@geq",
                                                 "qgdp-geq", "qgdp-q"]
    groups = report.method_groups(rows)
    assert groups[("hopper-medium", "diffusion_bc", "paper")]["oracle"] == (55.0, 5.0, 2)
    assert groups[("hopper-medium", "diffusion_bc@geq", "paper")]["oracle"] == (15.0, 5.0, 2)
