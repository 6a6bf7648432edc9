"""The engine's entry :func:`jaxtvfc.engine.run`, its options, and what users run on it.

* a Monte Carlo run of one scenario (no number varies across the batch: ``run_batch(cfg,
  broadcast_params(p, B), seed=0)``, a sweep spec with ``seeds = 2`` and no axis), on the
  engine's choice for it (``vmap``), gives each variant the numbers of :func:`jaxtvfc.simulate`
  with its key (issue 20 item 1: the ``vmap`` kernel raised "vmap must have at least one non-None
  value in in_axes"); the sweep's table rows are those runs;
* ``record=Record(every=k)`` (``run_batch(..., record_every=k)``) gives the summaries of the
  summary kernel and the trajectories of :func:`jaxtvfc.simulate`;
* the options are checked when built, naming the argument (:class:`jaxtvfc.engine.EngineError`);
* the scalarized engine's primitive inventory: every primitive of the closed loop over the
  engine matrix's Configs (``tests/test_engine_matrix.py``) is handled; an unhandled one is one
  ``ERROR:`` line at the CLI naming it and ``JAXTVFC_ENGINE=vmap``.

soa == vmap: ``tests/test_engine_matrix.py``.
"""

from __future__ import annotations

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
from jaxtvfc.noise import draw_key, draw_noise
from jaxtvfc.sweep.store import toml_dumps
from tests import tiny
from tests.helpers import tol

from .test_engine_matrix import ATTACKS, CASES, DETECTORS, _case

MEMBER = "2d_cl_gain_iso"  # the member of tests/test_batch.py (one compiled simulate)
MC = 2  # variants of the Monte Carlo batch: the sweep below runs its common-noise kernel (2 lanes, nothing varying)


def _close(a, b, err_msg=""):
    a, b = np.asarray(a), np.asarray(b)
    if np.issubdtype(a.dtype, np.floating):
        np.testing.assert_allclose(a, b, **tol(np.float64), err_msg=err_msg)
    else:
        np.testing.assert_array_equal(a, b, err_msg=err_msg)


def _simulated(key):
    return jax.device_get(jaxtvfc.simulate(tiny.scenario(MEMBER), key).summary)


def test_monte_carlo_of_one_scenario():
    """``run_batch(cfg, broadcast_params(p, B), seed=0)``, the README's Monte Carlo call, with no
    number varying (no batched input to the kernel but the keys): variant b is ``simulate(key_b)``;
    under common noise (no batched input at all) every variant is ``simulate(key)``."""
    sc = tiny.scenario(MEMBER)
    res = engine.run_batch(sc.config, engine.broadcast_params(sc.params, MC), seed=0).summary
    keys = engine.seed_keys(0, MC)
    for b in range(MC):
        ref = _simulated(keys[b])
        for f in ref._fields:
            _close(getattr(res, f)[b], getattr(ref, f), f"variant {b}: {f}")
    assert res.restoration_window[0] != res.restoration_window[1]  # independent draws differ
    # Common noise: every variant is the one run simulate(key); the twin is one for the chunk
    # (no number it reads varies: the path of every attack-only sweep).
    common = engine.run(sc.config, engine.broadcast_params(sc.params, MC), jr.key(1), noise="common").summary
    ref = _simulated(jr.key(1))
    for b in range(MC):
        for f in ref._fields:
            _close(getattr(common, f)[b], getattr(ref, f), f"common, variant {b}: {f}")


def test_trajectories_match_summaries():
    """``run_batch(..., record_every=1)`` runs ``vmap(simulate_one)`` with the keys the summary
    kernel uses: the same summaries, and each variant's trajectory is that of ``simulate``."""
    sc = tiny.scenario(MEMBER)
    pb = engine.broadcast_params(sc.params, MC)
    fast = engine.run_batch(sc.config, pb, seed=0).summary
    slow = engine.run_batch(sc.config, pb, seed=0, record_every=1)
    for f in fast._fields:
        _close(getattr(slow.summary, f), getattr(fast, f), f)
    assert slow.trajectory is not None
    for b, key in enumerate(engine.seed_keys(0, MC)):
        one = jax.device_get(jaxtvfc.simulate(sc, key).trajectory)
        for f in one._fields:
            _close(np.asarray(getattr(slow.trajectory, f))[b], getattr(one, f), f"variant {b}: {f}")


SPEC = """
[sweep]
base = "base.toml"
seeds = 2
metrics = ["restoration", "min_index", "restoration_window"]
"""


@pytest.fixture(scope="module")
def seeds_only(tmp_path_factory):
    """A sweep spec with ``seeds = 2`` and no axis over the member (the same Config)."""
    tmp = tmp_path_factory.mktemp("seeds_only")
    (tmp / "base.toml").write_text(toml_dumps(tiny.sections(MEMBER)))
    (tmp / "spec.toml").write_text(SPEC)
    return tmp


def test_sweep_of_seeds_without_an_axis(seeds_only, capsys):
    """``jaxtvfc sweep`` of a spec with ``seeds = 2`` and no axis (common noise, the default): one
    row per draw, row d the numbers of ``simulate`` with the draw's key ``fold_in(key(seed), d)``
    (each draw a chunk of one variant: the common-noise kernel of the Monte Carlo test above)."""
    out = seeds_only / "out"
    code = cli.main(["sweep", str(seeds_only / "spec.toml"), "--out", str(out), "--quiet"])
    assert code == 0, capsys.readouterr().err
    table = pd.read_parquet(out / "table.parquet")
    assert len(table) == 2
    for d in range(2):
        ref = _simulated(draw_key(jr.key(0), d))
        row = table.iloc[d]
        for col in ("restoration", "min_index", "restoration_window"):
            _close(row[col], getattr(ref, col), f"draw {d}: {col}")
    assert table["min_index"].nunique() == 2


def test_unhandled_primitive_is_one_error_line(seeds_only, monkeypatch, capsys):
    """A primitive the scalarized engine cannot evaluate on batched input (here ``mul``, taken out
    of its table) ends the CLI with exit 2 and one ``ERROR:`` line naming it and the workaround."""
    monkeypatch.setattr(_soa, "_ELEMENTWISE", _soa._ELEMENTWISE - {lax.mul_p})
    monkeypatch.setenv(engine.ENGINE_ENV, "soa")
    # Another duration than the member's: a Config no kernel was compiled for, so it is traced.
    code = cli.main(["sweep", str(seeds_only / "spec.toml"), "scenario.duration=0.31", "--out",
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


# The matrix's four cases hold every detector and attack kind, both dims, realism on and off, static
# and masked graphs.
INVENTORY = CASES


def test_primitive_inventory_of_the_closed_loop():
    """Every primitive with operands in the closed loop's jaxprs, over Configs of the engine
    matrix holding every detector, attack kind, dim, realism and topology, is one the scalarized
    engine evaluates on batched input; its tables hold primitive objects only."""
    for column, values in ((0, DETECTORS), (1, (2, 3)), (2, (False, True)), (3, (False, True))):
        assert {c[column] for c in INVENTORY} == set(values)
    assert {k for c in INVENTORY for k in c[5]} == set(ATTACKS)
    seen: set = set()
    for case in INVENTORY:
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
    sc = tiny.scenario(MEMBER)
    pb = engine.broadcast_params(sc.params, MC)
    bad = [
        (lambda: engine.Engine("fast"), "engine: one of soa, swarm, vmap"),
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
    # A noise mode's object is its name: the same kernel description, so no new compile.
    assert engine.NOISE_MODES == ("common", "independent", "hash")
    assert engine.CommonNoise() == engine.CommonNoise() and engine.CommonNoise() != engine.IndependentNoise()
    by_name = engine.run(sc.config, pb, jr.key(1), noise="common").summary
    n = engine.cache_size()
    by_object = engine.run(sc.config, pb, jr.key(1), noise=engine.CommonNoise()).summary
    assert engine.cache_size() == n
    for a, b in zip(by_name, by_object):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
