"""The sweep form of ``jaxtvfc sensitivity`` (:mod:`jaxtvfc.sensitivity.gradients`): at every grid row its
derivative equals the scenario form's for that variant and noise key, and central differences;
the run directory reads like a sweep's (``table``, ``heatmap``); resume; bad input exits 2.

One derivative sweep (3 x 2 grid, 2 draws, 0.6 s runs) runs once per module through
:func:`jaxtvfc.cli.main`; the other tests reuse it (and its compiled kernel).
"""

from __future__ import annotations

import json
import textwrap

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pandas as pd
import pytest

from jaxtvfc import cli
from jaxtvfc import sensitivity as S
from jaxtvfc.scenario import build_scenario
from jaxtvfc.sensitivity import gradients
from jaxtvfc.sweep import spec as specmod

BASE = """
[scenario]
name = "tiny"
duration = 0.6
mode = "none"
noise = true
record_every = 0
[[attack]]
agent = 2
kind = "additive"
t_start = 0.2
bias = [0.3, -0.2]
[metrics]
window = [0.2, 0.6]
"""

SPEC = """
[sweep]
base = "base.toml"
seeds = 2
seed = 3
metrics = ["restoration", "min_index"]
[[sweep.grid]]
key = "attack[0].delta"
values = [0.9, 1.1, 1.3]
[[sweep.grid]]
key = "gains.kappa_g"
values = [0.6, 1.0]
"""

WRT = "attack[0].delta,gains.kappa_g,attack[0].bias"
LABELS = ["attack[0].delta", "gains.kappa_g", "attack[0].bias[0]", "attack[0].bias[1]"]
OBJECTIVE = "mean_error"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sens_sweep")
    (tmp / "base.toml").write_text(textwrap.dedent(BASE))
    (tmp / "spec.toml").write_text(textwrap.dedent(SPEC))
    return tmp


@pytest.fixture(scope="module")
def run(files):
    """The derivative sweep, chunks of 4 rows (a draw's 6 rows: one full chunk, one padded)."""
    out = files / "out"
    rc = cli.main(["sensitivity", str(files / "spec.toml"), "--wrt", WRT, "--objective", OBJECTIVE,
                   "--out", str(out), "--chunk-size", "4", "--check-fd", "--fd-points", "0"])
    assert rc == 0
    return out


@pytest.mark.slow  # 27 s in the measured default run: out of the few-minute suite
def test_table_has_the_sweep_columns_then_the_derivatives(run):
    table = pd.read_parquet(run / "table.parquet")
    assert list(table.columns) == (
        ["variant", "draw", "group", "attack[0].delta", "gains.kappa_g", "restoration", "min_index", "recovered",
         "diverged", "J"] + [f"dJ/d{x}" for x in LABELS] + [f"elasticity/{x}" for x in LABELS]
        + [f"p/{x}" for x in LABELS])
    assert len(table) == 12 and table[["variant", "draw"]].drop_duplicates().shape[0] == 12
    # p is the grid point's value (swept keys) or the base file's (bias): the derivative is taken there
    np.testing.assert_array_equal(table["p/attack[0].delta"], table["attack[0].delta"])
    np.testing.assert_array_equal(table["p/gains.kappa_g"], table["gains.kappa_g"])
    assert (table["p/attack[0].bias[1]"] == -0.2).all()
    e = table["dJ/dgains.kappa_g"] * table["gains.kappa_g"] / table["J"]
    np.testing.assert_allclose(table["elasticity/gains.kappa_g"], e, rtol=1e-14)
    m = json.loads((run / "manifest.json").read_text())
    assert m["kind"] == "sensitivity" and m["sensitivity"]["mode"] == "forward"
    assert m["sensitivity"]["checkpoint"] is None and m["sensitivity"]["inputs"] == LABELS
    assert m["chunks"] == [dict(index=0, group=0, start=0, stop=4), dict(index=1, group=0, start=4, stop=6),
                           dict(index=2, group=0, start=6, stop=10), dict(index=3, group=0, start=10, stop=12)]


@pytest.mark.slow  # 10 s in the measured default run: out of the few-minute suite
def test_every_row_equals_the_scenario_form_of_its_variant(run, files):
    """Row (v, d): the scenario form (resolve_keys/apply_inputs/jacfwd of run_objectives) on the
    variant's own scenario, with the sweep's key fold_in(key(seed), d), to 1e-10."""
    table = pd.read_parquet(run / "table.parquet")
    spec = specmod.load_spec(files / "spec.toml")
    idx = specmod._point_indices(spec)
    docs = [specmod.variant_document(spec, tuple(int(i) for i in idx[v])) for v in range(spec.n_variants)]
    scs = [build_scenario(d) for d in docs]
    cfg = scs[0].config
    keys = WRT.split(",")
    inputs = [S.resolve_keys(d, sc.params, keys) for d, sc in zip(docs, scs)]
    j = S.OBJECTIVES.index(OBJECTIVE)

    offsets = np.cumsum([0] + [k.value.size for k in inputs[0]])

    @jax.jit
    def scenario_form(params, p0, key):  # p0 traced, so one compile serves every variant
        ins = [k._replace(value=p0[a:b]) for k, a, b in zip(inputs[0], offsets[:-1], offsets[1:])]

        def f(th):
            return S.run_objectives(cfg, S.apply_inputs(params, ins, th), key)[j]

        return f(p0), jax.jacfwd(f)(p0)

    for r in table.itertuples(index=False):
        v, d = int(r.variant), int(r.draw)
        p0 = jnp.concatenate([jnp.asarray(k.value) for k in inputs[v]])
        val, jac = scenario_form(scs[v].params, p0, jr.fold_in(jr.key(spec.seed), d))
        row = table[(table["variant"] == v) & (table["draw"] == d)].iloc[0]
        np.testing.assert_allclose(row["J"], float(val), rtol=1e-10)
        got = row[[f"dJ/d{x}" for x in LABELS]].to_numpy(float)
        np.testing.assert_allclose(got, np.asarray(jac), rtol=1e-10, atol=1e-12 * np.max(np.abs(jac)))
        np.testing.assert_allclose(row[[f"p/{x}" for x in LABELS]].to_numpy(float), np.asarray(p0), rtol=0)
    # the draws differ (noise on), and so do the grid points
    assert table.groupby("variant")["J"].nunique().min() == 2 and table["J"].nunique() == 12


@pytest.mark.slow  # 9 s in the measured default run: out of the few-minute suite
def test_rows_are_the_runs_of_the_sweep(run, files):
    """The metric columns equal ``jaxtvfc sweep``'s table of the same spec (its fast kernel, the
    same noise key per draw): each row is the run the sweep's row describes."""
    out = files / "plain"
    assert cli.main(["sweep", str(files / "spec.toml"), "--out", str(out), "--quiet"]) == 0
    a, b = pd.read_parquet(out / "table.parquet"), pd.read_parquet(run / "table.parquet")
    pd.testing.assert_frame_equal(b[list(a.columns)], a, check_exact=False, rtol=1e-12, atol=1e-14)


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_central_differences_agree_at_every_row(run):
    fd = pd.read_parquet(run / "fd.parquet")
    assert len(fd) == 12 * len(LABELS) and list(fd["input"][:4]) == LABELS
    assert np.all(np.abs(fd["fd"]) > 1e-6)  # every input moves the objective here
    assert fd["rel_err"].max() < 1e-5, fd.sort_values("rel_err").tail()
    m = json.loads((run / "manifest.json").read_text())
    assert set(m["sensitivity"]["fd"]["max_rel_err"]) == set(LABELS) and m["sensitivity"]["fd"]["rows"] == 12


@pytest.mark.slow  # 1 s in the measured default run: out of the few-minute suite
def test_heatmap_and_table_read_the_run(run, tmp_path, capsys):
    from jaxtvfc.analysis import sweep_plots

    png = tmp_path / "d.png"
    assert cli.main(["heatmap", str(run), "--x", "attack[0].delta", "--y", "gains.kappa_g",
                     "--metric", "dJ/dattack[0].delta", "--out", str(png)]) == 0
    assert png.stat().st_size > 1000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fig, _ = sweep_plots.heatmap_run(run, x="attack[0].delta", y="gains.kappa_g", metric="dJ/dgains.kappa_g",
                                     path=tmp_path / "k")
    mesh = fig.axes[0].collections[0]
    lo, hi = mesh.get_clim()
    assert mesh.get_cmap().name == "RdBu_r" and lo == -hi  # diverging, centred on 0
    assert fig.axes[-1].get_ylabel() == "dJ/d gains.kappa_g [m]"  # mean_error is in m, kappa_g dimensionless
    sweep_plots.close(fig)
    capsys.readouterr()
    assert cli.main(["table", str(run), "--by", "gains.kappa_g"]) == 0
    head = capsys.readouterr().out.splitlines()[0]
    assert " J_mean " in head and "dJ/dattack[0].delta_mean" in head and "elasticity/gains.kappa_g_ci_low" in head


@pytest.mark.slow  # 1 s in the measured default run: out of the few-minute suite
def test_rerun_resumes_and_other_runs_are_refused(run, files, capsys):
    spec = str(files / "spec.toml")
    capsys.readouterr()
    assert cli.main(["sensitivity", spec, "--wrt", WRT, "--objective", OBJECTIVE, "--out", str(run)]) == 0
    assert "0 chunk(s) run, 4 already done" in capsys.readouterr().out
    assert cli.main(["sensitivity", spec, "--wrt", WRT, "--objective", "final_error", "--out", str(run)]) == 2
    assert "another sensitivity run" in capsys.readouterr().err
    assert cli.main(["sweep", spec, "--out", str(run)]) == 2  # a plain sweep never mixes into it
    assert "another sweep" in capsys.readouterr().err


@pytest.mark.slow  # 1 s in the measured default run: out of the few-minute suite
def test_interrupted_run_resumes_to_the_same_table(run, files, tmp_path):
    spec = specmod.load_spec(files / "spec.toml")
    out = tmp_path / "part"
    with pytest.raises(gradients.runmod.Interrupted):
        gradients.run_gradients(spec, out, WRT.split(","), OBJECTIVE, chunk_size=4, max_chunks=3)
    res = gradients.run_gradients(spec, out, WRT.split(","), OBJECTIVE)
    assert (res.ran, res.skipped) == (1, 3)
    pd.testing.assert_frame_equal(res.table, pd.read_parquet(run / "table.parquet"), check_exact=True)


@pytest.mark.slow  # 2 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("wrt, objective, field, phrase", [
    ("scenario.mode", OBJECTIVE, "scenario.mode", "structure key"),
    ("attack[0].agent", OBJECTIVE, "attack[0].agent", "a flag"),
    ("gains.kappa_q", OBJECTIVE, "gains.kappa_q", "allowed: gains.kappa_f, gains.kappa_g"),
    ("attack[1].delta", OBJECTIVE, "attack[1].delta", "1 [[attack]] table(s)"),
    ("gains.kappa_g,gains.kappa_g", OBJECTIVE, "gains.kappa_g", "twice"),
    ("gains.kappa_g", "max_error", "--objective", "allowed: restoration_window, rbar_exp"),
])
def test_bad_input_exits_2_naming_it(files, tmp_path, capsys, wrt, objective, field, phrase):
    rc = cli.main(["sensitivity", str(files / "spec.toml"), "--wrt", wrt, "--objective", objective,
                   "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith(f"ERROR: {field}: ") and phrase in err and "Traceback" not in err, err
    assert not (tmp_path / "o").exists()  # refused before anything is written


@pytest.mark.slow  # 7 s in the measured default run: out of the few-minute suite
def test_hash_noise_sweeps_but_is_refused_by_the_derivative_sweep(files, tmp_path, capsys):
    """``hash`` is a spec's noise like the others (the one vocabulary): ``jaxtvfc sweep`` runs it,
    row (v, d) drawing the engine's counter hash from ``fold_key(key(seed), d, v)``; the derivative
    sweep refuses it (no one-scenario form), naming the modes it takes."""
    from jaxtvfc import engine
    from jaxtvfc.noise import fold_key

    spec_path = str(files / "spec.toml")
    rc = cli.main(["sensitivity", spec_path, "sweep.noise=\"hash\"", "--wrt", "gains.kappa_g",
                   "--objective", OBJECTIVE, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("ERROR: sweep.noise: ") and "common, independent" in err, err
    out = tmp_path / "hash"
    assert cli.main(["sweep", spec_path, "sweep.noise=\"hash\"", "--out", str(out), "--quiet"]) == 0
    table = pd.read_parquet(out / "table.parquet")
    pl = specmod.plan(specmod.load_spec(files / "spec.toml"))  # the noise mode does not change the plan
    (g,) = pl.groups
    B = g.size
    rows = np.arange(B * pl.spec.seeds)  # draw-major
    local, draws = rows % B, rows // B
    params = g.params._make(
        np.asarray(x)[local] if n in g.varying else np.broadcast_to(np.asarray(x), (len(rows),) + np.shape(x))
        for n, x in zip(g.params._fields, g.params))
    keys = fold_key(jr.key(pl.spec.seed), draws, g.variants[local])
    ref = engine.run(g.config, params, keys, noise="hash", vary=g.varying).summary
    got = table.set_index(["variant", "draw"]).loc[list(zip(g.variants[local], draws))]
    np.testing.assert_allclose(got["min_index"].to_numpy(), ref.min_index, rtol=1e-12)
    np.testing.assert_allclose(got["restoration"].to_numpy(), ref.restoration, rtol=1e-12, atol=1e-14)


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_a_key_whose_shape_changes_across_groups_is_refused(files, tmp_path, capsys):
    (files / "dims.toml").write_text(textwrap.dedent("""
        [sweep]
        base = "base.toml"
        [[sweep.zip]]
        keys = ["scenario.dim", "attack[0].bias"]
        values = [[2, [0.3, -0.2]], [3, [0.3, -0.2, 0.1]]]
        """))
    rc = cli.main(["sensitivity", str(files / "dims.toml"), "--wrt", "gains.kappa_g,attack[0].bias",
                   "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("ERROR: attack[0].bias: has 2 input(s) in group 0 and 3 in group 1"), err


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_scenario_only_flags_and_memory_are_checked(files, tmp_path, capsys):
    spec = str(files / "spec.toml")
    assert cli.main(["sensitivity", spec, "--wrt", "gains.kappa_g", "--seeds", "4"]) == 2
    assert "sweep.seeds=K" in capsys.readouterr().err
    assert cli.main(["sensitivity", spec, "--wrt", "gains.kappa_g", "--memory", "1MiB",
                     "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ERROR: --memory: the derivative sweep needs about ") and "forward mode" in err
    assert cli.main(["sensitivity", str(files / "base.toml"), "--wrt", "gains.kappa_g", "--out", "x"]) == 2
    assert "applies to a sweep spec" in capsys.readouterr().err


@pytest.mark.slow
def test_two_groups_independent_noise_and_reverse_mode(files, tmp_path):
    """A structure axis (two compiled groups), independent noise, and --mode reverse (nested
    checkpoints) against forward mode and the scenario form with the row's own key."""
    (tmp_path / "base.toml").write_text(textwrap.dedent(BASE))
    (tmp_path / "spec.toml").write_text(textwrap.dedent("""
        [sweep]
        base = "base.toml"
        seeds = 2
        noise = "independent"
        [[sweep.grid]]
        key = "scenario.mode"
        values = ["none", "cl"]
        [[sweep.grid]]
        key = "attack[0].delta"
        values = [0.9, 1.2]
        """))
    spec = specmod.load_spec(tmp_path / "spec.toml")
    keys = ["attack[0].delta", "estimator.chi"]
    fwd = gradients.run_gradients(spec, tmp_path / "f", keys, "restoration_window")
    rev = gradients.run_gradients(spec, tmp_path / "r", keys, "restoration_window", mode="reverse")
    assert (fwd.mode, rev.mode, rev.checkpoint) == ("forward", "reverse", "nested")
    assert sorted(fwd.table["group"].unique()) == [0, 1] and len(fwd.table) == 8
    cols = [f"dJ/d{k}" for k in keys]
    np.testing.assert_allclose(rev.table[cols].to_numpy(), fwd.table[cols].to_numpy(), rtol=1e-9,
                               atol=1e-12 * np.abs(fwd.table[cols].to_numpy()).max())
    idx = specmod._point_indices(spec)
    for _, row in fwd.table.iterrows():
        v, d = int(row["variant"]), int(row["draw"])
        doc = specmod.variant_document(spec, tuple(int(i) for i in idx[v]))
        sc = build_scenario(doc)
        ins = S.resolve_keys(doc, sc.params, keys)
        theta = jnp.concatenate([jnp.asarray(k.value) for k in ins])
        key = jr.fold_in(jr.fold_in(jr.key(spec.seed), d), v)
        jac = jax.jit(jax.jacfwd(lambda th: S.run_objectives(sc.config, S.apply_inputs(sc.params, ins, th), key)[0]))(
            theta)
        np.testing.assert_allclose(row[cols].to_numpy(float), np.asarray(jac),
                                   rtol=1e-10, atol=1e-12 * float(np.max(np.abs(jac))) + 1e-300)
