"""Toy-bandit study (paper section 5 / appendix B): generator statistics, ground-truth reward,
metrics, and the --quick CLI run's summary.json schema."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qgdp_jax.studies import toy

KEYS = {"dataset", "method", "param", "value", "guidance", "n", "mean_reward", "mean_radius",
        "frac_outside", "diversity"}


@pytest.mark.parametrize("name", toy.DATASETS)
def test_generator_matches_appendix_b(name):
    rset = np.asarray(toy.REWARD_SETS[name], np.float32)
    pts, rew, ring = (np.asarray(x) for x in toy.generate(jax.random.PRNGKey(3), rset))
    assert pts.shape == (10_000, 2) and rew.shape == (10_000,)
    assert set(np.unique(ring)) == set(range(1, 11))
    counts = np.bincount(ring, minlength=11)[1:]
    assert np.all(np.abs(counts - 1000) < 150)  # uniform ring index
    radius = np.linalg.norm(pts, axis=-1)
    for i in range(1, 11):
        sel = ring == i
        # E|r_i u + 0.2 e| ~= r_i + 0.2^2 / (2 r_i): within 0.05 of i/2 for every ring
        assert abs(np.median(radius[sel]) - i / 2) < 0.05, (i, np.median(radius[sel]))
        assert abs(rew[sel].mean() - rset[i - 1]) < 0.03
        assert abs(rew[sel].std() - 0.2) < 0.03
    # position noise: the radial spread about the ring is 0.2
    assert abs(np.std(radius[ring == 10] - 5.0) - 0.2) < 0.02
    # angles are uniform
    ang = np.arctan2(pts[:, 1], pts[:, 0])
    hist, _ = np.histogram(ang, bins=8, range=(-math.pi, math.pi))
    assert np.all(np.abs(hist - 1250) < 150)


def test_true_reward_interpolates_and_extrapolates():
    inc, dec, mid = (toy.REWARD_SETS[k] for k in ("increasing", "decreasing", "middle"))
    r = jnp.asarray([0.5, 1.25, 5.0, 5.5, 6.0, 0.25])
    pts = jnp.stack([r, jnp.zeros_like(r)], -1)
    np.testing.assert_allclose(toy.true_reward(pts, inc), [1, 2.5, 10, 11, 12, 0.5], atol=1e-5)
    np.testing.assert_allclose(toy.true_reward(pts, dec), [10, 8.5, 1, 0, -1, 10.5], atol=1e-5)
    np.testing.assert_allclose(toy.true_reward(pts, mid), [1, 4, 1, -1, -3, 0], atol=1e-5)
    # rotation invariance
    rot = jnp.stack([jnp.zeros_like(r), -r], -1)
    np.testing.assert_allclose(toy.true_reward(rot, mid), toy.true_reward(pts, mid), atol=1e-5)


def test_metrics_on_the_data_itself():
    rset = toy.REWARD_SETS["increasing"]
    pts, rew, _ = toy.generate(jax.random.PRNGKey(0), jnp.asarray(rset, jnp.float32))
    m = toy.sample_metrics(pts, rset)
    assert abs(m["mean_reward"] - 5.5) < 0.15 and abs(m["mean_reward"] - float(rew.mean())) < 0.1
    assert abs(m["mean_radius"] - 2.75) < 0.1
    assert m["frac_outside"] < 0.01          # 2-sigma tail of the outer ring only (~2.3% of 10%)
    assert m["diversity"] > 0.99 and m["angular_coverage"] == 1.0
    # one direction only -> diversity 0, coverage 1/36
    line = np.stack([np.linspace(6, 7, 100), np.zeros(100)], -1)
    d = toy.sample_metrics(line, rset)
    assert d["diversity"] == 0.0 and d["frac_outside"] == 1.0
    assert d["angular_coverage"] == pytest.approx(1 / 36)


def test_seed_summary_by_hand():
    base = {"n": 4, "mean_radius": 1.0, "radius_std": 0.0, "diversity": 1.0,
            "angular_coverage": 1.0}
    per_seed = [{**base, "mean_reward": 1.0, "frac_outside": 0.0},
                {**base, "mean_reward": 3.0, "frac_outside": 0.5}]
    s = toy.seed_summary(per_seed)
    assert s["num_seeds"] == 2 and s["n"] == 4
    assert s["mean_reward"] == 2.0 and s["mean_reward_std"] == 1.0   # numpy std, ddof 0
    assert s["frac_outside"] == 0.25 and s["frac_outside_std"] == 0.25
    assert s["mean_radius_std"] == 0.0
    assert s["per_seed"] == {"mean_reward": [1.0, 3.0], "frac_outside": [0.0, 0.5]}


def test_reward_curves_sorts_and_keeps_std():
    recs = [{"method": "qgdp-q", "dataset": "increasing", "guidance": 1.0, "value": v,
             "mean_reward": m, "mean_reward_std": s}
            for v, m, s in ((1.1, 9.0, 0.3), (0.5, 5.0, 0.1))]
    q, mu, sd = toy.reward_curves(recs, "qgdp-q", "increasing", 1.0)
    np.testing.assert_allclose(q, [0.5, 1.1]), np.testing.assert_allclose(mu, [5.0, 9.0])
    np.testing.assert_allclose(sd, [0.1, 0.3])
    assert toy.reward_curves(recs, "qgdp-geq", "increasing", 1.0) is None


def test_dataset_is_a_bandit():
    pts, rew, _ = toy.generate(jax.random.PRNGKey(0), jnp.arange(1.0, 11.0))
    ds = toy.make_toy_dataset(pts, rew)
    assert ds.obs_dim == 1 and ds.action_dim == 2
    assert np.all(np.asarray(ds.terminals) == 1) and np.all(np.asarray(ds.observations) == 0)
    np.testing.assert_allclose(np.asarray(ds.actions) * toy.ACTION_SCALE, pts, rtol=1e-6)
    assert float(jnp.abs(ds.actions).max()) < toy.MAX_ACTION


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    from experiments import toy as cli
    out = tmp_path_factory.mktemp("toy_quick")
    # no persistent XLA cache: the CLI's default (~/.cache/qgdp_jax/xla) would write into the
    # user's home and, set in this process, stay on for every later test of the session
    cli.main(["--quick", "--cache-dir", "", "--out", str(out)])
    assert not jax.config.jax_compilation_cache_dir
    return out


@pytest.mark.long
def test_quick_run_schema(quick_run):
    records = json.loads((quick_run / "summary.json").read_text())
    assert isinstance(records, list) and records
    for r in records:
        assert KEYS <= set(r), set(r)
        assert r["dataset"] in toy.DATASETS
        assert r["method"] in toy.METHODS
        assert r["param"] == toy.SWEEP_PARAM[r["method"]]
        if r["method"].startswith("qgdp"):
            assert r["param"] == "q" and isinstance(r["guidance"], float)
        else:
            assert r["guidance"] is None
        assert r["n"] == toy.QUICK.num_samples and r["num_seeds"] == toy.QUICK.num_seeds == 2
        for k in toy.PER_SEED_KEYS:   # the mean over seeds is the mean of the seeds' values
            assert len(r["per_seed"][k]) == 2
            assert r[k] == pytest.approx(np.mean(r["per_seed"][k]))
            assert r[f"{k}_std"] == pytest.approx(np.std(r["per_seed"][k]))
        for k in ("value", "mean_reward", "mean_radius", "frac_outside", "diversity"):
            assert isinstance(r[k], float) and math.isfinite(r[k]), (k, r)
        assert 0.0 <= r["frac_outside"] <= 1.0 and 0.0 <= r["diversity"] <= 1.0
        assert 0.0 <= r["mean_radius"] <= 8.0 * math.sqrt(2) + 1e-6
    # every dataset x method, and the full (q, lambda) grid for qGDP
    combos = {(r["dataset"], r["method"]) for r in records}
    assert combos == {(d, m) for d in toy.DATASETS for m in toy.METHODS}
    for d in toy.DATASETS:
        for m in ("qgdp-q", "qgdp-geq"):
            grid = {(r["value"], r["guidance"]) for r in records
                    if r["dataset"] == d and r["method"] == m}
            assert grid == {(q, l) for q in toy.QUICK.q_grid for l in toy.QUICK.guidance_grid}
    assert {0.5, 0.7, 0.9, 1.0, 1.1, 1.3} <= set(toy.FULL.q_grid)
    assert set(toy.FULL.guidance_grid) == {0.3, 1.0, 3.0}
    assert toy.FULL.num_seeds >= 5 and toy.FULL.label_unit == "lower"
    # seeds draw their own data and training noise: they differ
    assert any(r["mean_reward_std"] > 0 for r in records)
    for f in ("figure1.png", "figure2.png", "figure3.png", "figure4.png", "run_info.json",
              "tables.md"):
        assert (quick_run / f).stat().st_size > 0


@pytest.mark.long
def test_quick_run_qgdp_q_reward_rises_with_q_on_increasing(quick_run):
    """Paper's first claim in its most robust form (seen in every run so far): on 'increasing',
    asking qGDP-Q for a higher quantile gives higher-reward samples (q 0.5 -> 1.0, lambda >= 1;
    mean over the quick run's two seeds)."""
    records = json.loads((quick_run / "summary.json").read_text())
    r = {(x["value"], x["guidance"]): x["mean_reward"] for x in records
         if x["dataset"] == "increasing" and x["method"] == "qgdp-q"}
    for lam in (1.0, 3.0):
        assert r[(1.0, lam)] > r[(0.5, lam)] + 1.0, (lam, r)


@pytest.mark.parametrize("argv, message", [
    (["--seeds", "0"], "--seeds must be >= 1"),
    (["--datasets", "spiral"], "--datasets wants a comma list of increasing"),
    (["--label-unit", "middle"], "invalid choice"),
    (["--compare", "nodir"], "--compare wants NAME=DIR"),
])
def test_cli_rejects_bad_input(tmp_path, capsys, argv, message):
    from experiments import toy as cli
    out = tmp_path / "out"
    assert cli.main(argv + ["--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()
