"""The engine's entry :func:`jaxtvfc.engine.run`, its options, and what users run on it.

* a Monte Carlo run of one scenario (no number varies across the batch: ``run_batch(cfg,
  broadcast_params(p, B), seed=0)``, a sweep spec with ``seeds = 4`` and no axis) runs on both
  engines and gives each variant the numbers of :func:`jaxtvfc.simulate` with its key (issue 20
  item 1: the ``vmap`` kernel raised "vmap must have at least one non-None value in in_axes");
* the options are checked when built, naming the argument (:class:`jaxtvfc.engine.EngineError`);
* the scalarized engine's primitive inventory: every primitive of the closed loop over the
  engine matrix's Configs (``tests/test_engine_matrix.py``) is handled; an unhandled one is one
  ``ERROR:`` line at the CLI naming it and ``JAXTVFC_ENGINE=vmap``.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pandas as pd
import pytest
from jax import lax
from jax.extend.core import Primitive

import jaxtvfc
from jaxtvfc import cli, engine, metrics
from jaxtvfc._simulate import init_sim, init_system, system_step
from jaxtvfc.engine import _soa
from jaxtvfc.noise import draw_noise

from .test_engine_matrix import CASES, _case

REPO = Path(__file__).resolve().parents[1]

TINY = dict(
    scenario=dict(n_agents=3, mode="cl_gain", duration=0.05, record_every=0),
    graph=dict(kind="path"),
    attack=[dict(agent=1, kind="additive", t_start=0.02, bias=[1.0, -0.5])],
    tuning=dict(t_tune=0.0),
    metrics=dict(window=[0.0, 0.05]),
)


def _close(a, b, err_msg=""):
    a, b = np.asarray(a), np.asarray(b)
    if np.issubdtype(a.dtype, np.floating):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12, err_msg=err_msg)
    else:
        np.testing.assert_array_equal(a, b, err_msg=err_msg)


@pytest.mark.slow  # 42 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("kind", engine.ENGINES)
def test_monte_carlo_of_one_scenario(kind, monkeypatch):
    """``run_batch(cfg, broadcast_params(p, B), seed=0)``, the README's Monte Carlo call, with no
    number varying: variant b is ``simulate(key_b)``; under common noise every variant is the one
    run ``simulate(key)``."""
    monkeypatch.setenv(engine.ENGINE_ENV, kind)  # the documented switch (the call is below SOA_MIN_WORK)
    sc = jaxtvfc.make_scenario(**TINY)
    B = 3
    pb = engine.broadcast_params(sc.params, B)
    res = engine.run_batch(sc.config, pb, seed=0)
    keys = engine.seed_keys(0, B)
    for b in range(B):
        ref = jax.device_get(jaxtvfc.simulate(sc, keys[b], record_every=0).summary)
        for f in ref._fields:
            _close(getattr(res.summary, f)[b], getattr(ref, f), f"{kind} {f}")
    assert np.ptp(res.summary.min_index) > 0  # independent draws differ
    common = engine.run(sc.config, pb, jr.key(1), noise="common").summary
    ref = jax.device_get(jaxtvfc.simulate(sc, jr.key(1), record_every=0).summary)
    for f in ref._fields:
        for b in range(B):
            _close(getattr(common, f)[b], getattr(ref, f), f"{kind} common {f}")


BASE = """
[scenario]
name = "tiny"
n_agents = 3
duration = 0.05
mode = "cl_gain"
[graph]
kind = "path"
[tuning]
t_tune = 0.0
[[attack]]
agent = 1
kind = "additive"
t_start = 0.02
bias = [1.0, 1.0]
[metrics]
window = [0.0, 0.05]
"""

SPEC = """
[sweep]
base = "base.toml"
seeds = 4
metrics = ["restoration", "min_index"]
"""


@pytest.fixture(scope="module")
def seeds_only(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("seeds_only")
    (tmp / "base.toml").write_text(textwrap.dedent(BASE))
    (tmp / "spec.toml").write_text(textwrap.dedent(SPEC))
    return tmp


@pytest.mark.slow  # 16 s in the measured default run: out of the few-minute suite
def test_sweep_of_seeds_without_an_axis(seeds_only, monkeypatch, capsys):
    """``jaxtvfc sweep`` of a spec with ``seeds = 4`` and no axis: the same table on both engines,
    one row per draw, the draws different."""
    tables = {}
    for kind in engine.ENGINES:
        monkeypatch.setenv(engine.ENGINE_ENV, kind)
        out = seeds_only / f"out-{kind}"
        code = cli.main(["sweep", str(seeds_only / "spec.toml"), "--out", str(out), "--quiet"])
        assert code == 0, capsys.readouterr().err
        tables[kind] = pd.read_parquet(out / "table.parquet")
    soa, vm = tables["soa"], tables["vmap"]
    assert len(soa) == 4 and soa["min_index"].nunique() == 4
    assert list(soa.columns) == list(vm.columns)
    for col in soa.columns:
        _close(soa[col].to_numpy(), vm[col].to_numpy(), col)


@pytest.mark.slow  # 1 s in the measured default run: out of the few-minute suite
def test_unhandled_primitive_is_one_error_line(seeds_only, monkeypatch, capsys):
    """A primitive the scalarized engine cannot evaluate on batched input (here ``mul``, taken out
    of its table) ends the CLI with exit 2 and one ``ERROR:`` line naming it and the workaround."""
    monkeypatch.setattr(_soa, "_ELEMENTWISE", _soa._ELEMENTWISE - {lax.mul_p})
    monkeypatch.setenv(engine.ENGINE_ENV, "soa")
    # Another duration than the other sweep's: a Config no kernel was compiled for, so it is traced.
    code = cli.main(["sweep", str(seeds_only / "spec.toml"), "scenario.duration=0.06", "--out",
                     str(seeds_only / "out-err"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("ERROR:"), err
    assert "'mul'" in lines[0] and "JAXTVFC_ENGINE=vmap" in lines[0]
    assert "Traceback" not in err


def _one_scenario_args(cfg, pb):
    """The functions the scalarized kernel evaluates, with one scenario's abstract arguments."""
    p = jax.tree.map(lambda x: x[0], pb)
    st = jax.eval_shape(lambda: init_sim(cfg, p))
    k = jax.ShapeDtypeStruct((), jnp.int32)
    z = jax.eval_shape(lambda: draw_noise(cfg, jr.key(0), jnp.zeros((), jnp.int32), p.x0.dtype))
    _, out, alarm = jax.eval_shape(lambda s, zz: system_step(cfg, p, s, jnp.int32(0), zz), st.system, z)
    return {
        "init_system": (lambda pp: init_system(cfg, pp), (p,)),
        "system_step": (lambda pp, s, kk, zz: system_step(cfg, pp, s, kk, zz), (p, st.system, k, z)),
        "init_metrics": (lambda pp: metrics.init_metrics(cfg, pp), (p,)),
        "metrics_step": (
            lambda pp, m, kk, i, r, a, act, dv, pos, des: metrics.metrics_step(cfg, pp, m, kk, i, r, a, act, dv,
                                                                               pos - des),
            (p, st.metrics, k, out.index, out.index, alarm, out.attack_active, out.diverged, out.position,
             out.desired)),
        "finalize": (lambda pp, m: metrics.finalize(cfg, pp, m, cfg.n_steps), (p, st.metrics)),
    }


def test_primitive_inventory_of_the_closed_loop():
    """Every primitive with operands in the closed loop's jaxprs, over the engine matrix's
    Configs (every detector, attack kind, dim, realism, topology), is one the scalarized engine
    evaluates on batched input; its tables hold primitive objects only."""
    seen: set = set()
    for case in CASES:
        cfg, pb = _case(*case)
        for name, (fn, args) in _one_scenario_args(cfg, pb).items():
            missing = _soa.unhandled(fn, *args)
            assert not missing, f"{case[:5]} {name}: {sorted(p.name for p in missing)}"
            seen |= _soa.primitives(fn, *args)
    handled = _soa.handled_primitives()
    assert all(isinstance(p, Primitive) for p in handled)
    # The inventory is not vacuous: the closed loop uses calls, indexing and reductions.
    assert {"jit", "gather", "scatter-add", "reduce_sum", "select_n"} <= {p.name for p in seen}


def test_options_are_checked_when_built():
    sc = jaxtvfc.make_scenario(**TINY)
    pb = engine.broadcast_params(sc.params, 2)
    bad = [
        (lambda: engine.Engine("fast"), "engine: one of soa, vmap"),
        (lambda: engine.Engine(unroll=0), "engine.unroll"),
        (lambda: engine.Chunks(0), "chunks.size"),
        (lambda: engine.Chunks(2, devices=[]), "chunks.devices"),
        (lambda: engine.Record(every=-1), "record.every"),
        (lambda: engine.Record(every=2, n_steps=3), "record: n_steps"),
        (lambda: engine.run(sc.config, pb, jr.key(0), noise="crn"), "noise: one of common, independent, hash"),
        (lambda: engine.run(sc.config, pb, jr.split(jr.key(0), 2), noise="common"), "noise 'common' takes one key"),
        (lambda: engine.run(sc.config, pb, jr.split(jr.key(0), 3)), "3 per-variant keys for a batch of 2"),
        (lambda: engine.run(sc.config, pb, 0), "key: give a typed PRNG key"),
        (lambda: engine.run(sc.config, pb, jr.key(0), vary=["kappa"]), "vary names unknown Params fields"),
        (lambda: engine.run(sc.config, lambda a, b: engine.take(pb, a, b), jr.key(0)), "batch: required"),
        (lambda: engine.run(sc.config, pb, jr.key(0), noise="hash", record=engine.Record(every=2)), "'hash'"),
        (lambda: engine.run(sc.config, pb, jr.key(0), engine="soa", record=engine.Record(every=2)), "vmap kernel"),
    ]
    for make, message in bad:
        with pytest.raises(engine.EngineError, match=message.replace("(", r"\(")):
            make()
    assert issubclass(engine.EngineError, jaxtvfc.JaxtvfcError) and issubclass(engine.EngineError, ValueError)
    assert engine.Chunks(3, devices=jax.devices()).devices == tuple(jax.devices())
    assert engine.Engine("soa") == engine.Engine("soa", bake_shared=False, unroll=1)  # frozen, by value


@pytest.mark.slow  # 32 s in the measured default run: out of the few-minute suite
def test_trajectories_match_summaries():
    """``record=Record(every=k)`` runs ``vmap(simulate_one)`` with the keys the summary kernel
    uses: the same summaries (independent and common noise), and the trajectory of ``simulate``."""
    sc = jaxtvfc.make_scenario(**TINY)
    pb = engine.broadcast_params(sc.params, 2)._replace(kappa_f=jnp.array([2.0, 3.0]))
    for noise in ("independent", "common"):
        fast = engine.run(sc.config, pb, jr.key(5), noise=noise, engine="vmap").summary
        slow = engine.run(sc.config, pb, jr.key(5), noise=noise, chunks=1, record=engine.Record(every=2))
        for f in fast._fields:
            _close(getattr(slow.summary, f), getattr(fast, f), f"{noise} {f}")
    one = jaxtvfc.simulate(sc, jr.key(5), params=jax.tree.map(lambda x: x[1], pb), record_every=2)
    assert slow.trajectory is not None and one.trajectory is not None
    np.testing.assert_allclose(slow.trajectory.index[1], np.asarray(one.trajectory.index), rtol=1e-12)
