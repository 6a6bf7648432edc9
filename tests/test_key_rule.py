"""One Monte Carlo key rule (:func:`jaxtvfc.noise.draw_key`): every command that runs K draws of one
scenario with seed s runs the same K noise streams, so their rows are the same numbers.

Compared row by row, exactly (the same kernel inputs give the same bits): ``engine.run_batch`` with
``seed = s`` over K draws, and ``jaxtvfc sweep`` of a spec with ``seeds = K``, ``seed = s`` and no
axis, under both noise modes (a one-variant sweep's draw d is variant 0's: :math:`k_{d,0}`); the
triangle's K draws (``jaxtvfc triangle --seeds K``: trajectories, so to 1e-12). The keys
``jaxtvfc sensitivity --seeds K --seed s`` and ``jaxtvfc paper --seeds K`` hand their kernels are
caught at the call and compared with ``run_batch``'s (seed 0 for the paper). The rule itself
(threefry of the counter (v, d), ``fold_in`` at v = 0) is tests/test_noise.py's.
"""

from __future__ import annotations

import tomllib

import jax.random as jr
import numpy as np
import pandas as pd
import pytest

from jaxtvfc import cli, engine
from jaxtvfc.sweep.store import toml_dumps
from tests import tiny

MEMBER = "2d_cl_gain_iso"  # the member of tests/test_batch.py (one compiled simulate)
K, SEED = 4, 3
COLUMNS = ("restoration", "min_index", "restoration_window", "time_to_recover")


@pytest.fixture(scope="module")
def batch_rows():
    sc = tiny.scenario(MEMBER)
    res = engine.run_batch(sc.config, engine.broadcast_params(sc.params, K), seed=SEED).summary
    return {c: np.asarray(getattr(res, c)) for c in COLUMNS}


@pytest.mark.parametrize("noise", ["common", "independent"])
def test_run_batch_and_a_k_seed_sweep_give_the_same_rows(batch_rows, noise, tmp_path, capsys):
    (tmp_path / "base.toml").write_text(toml_dumps(tiny.sections(MEMBER)))
    (tmp_path / "spec.toml").write_text(
        f'[sweep]\nbase = "base.toml"\nseeds = {K}\nseed = {SEED}\nnoise = "{noise}"\n'
        f"metrics = {list(COLUMNS)!r}\n".replace("'", '"'))
    code = cli.main(["sweep", str(tmp_path / "spec.toml"), "--out", str(tmp_path / "out"), "--quiet"])
    assert code == 0, capsys.readouterr().err
    table = pd.read_parquet(tmp_path / "out" / "table.parquet").sort_values("draw")
    assert table["draw"].tolist() == list(range(K))
    for c in COLUMNS:
        np.testing.assert_array_equal(table[c].to_numpy(), batch_rows[c], err_msg=f"{noise}: {c}")
    assert table["min_index"].nunique() == K  # K distinct draws, not one repeated


def _same_keys(a, b):
    np.testing.assert_array_equal(jr.key_data(a), jr.key_data(b))


def test_the_triangles_draws_are_run_batchs_rows(batch_rows):
    from jaxtvfc.views.triangle import _draws

    _, summ = _draws(tiny.scenario(MEMBER), K, SEED, 1)
    for c in COLUMNS:  # the trajectory kernel (vmap of simulate_one) against the summary kernel
        np.testing.assert_allclose(summ[c], batch_rows[c], rtol=1e-12, atol=1e-12, err_msg=c)


class _Caught(Exception):
    pass


def test_sensitivity_and_paper_hand_their_kernels_run_batchs_keys(monkeypatch):
    import jaxtvfc.sensitivity.local as local
    from jaxtvfc.analysis import paper, paper_cases

    caught = {}

    def kernel(*a, **kw):
        def fn(theta, keys):
            caught["sensitivity"] = keys
            raise _Caught
        return fn

    monkeypatch.setattr(local, "_kernel", kernel)
    sc = tiny.scenario(MEMBER)
    doc = tomllib.loads(toml_dumps(tiny.sections(MEMBER)))
    with pytest.raises(_Caught):
        local.local_sensitivity(doc, sc, ["gains.kappa_g"], local.LocalOptions(seeds=K, seed=SEED))
    _same_keys(caught["sensitivity"], engine.seed_keys(SEED, K))

    def run_batch(cfg, params, keys=None, **kw):
        caught["paper"] = keys
        raise _Caught

    monkeypatch.setattr(engine, "run_batch", run_batch)
    scenarios = paper_cases.load_cases(quick=True)
    cfg, cases = paper._groups(scenarios)[0]
    with pytest.raises(_Caught):
        paper._run_group(scenarios, K, cfg, cases)
    spans, _ = paper._spans(cases, K)
    for _, a, b in spans:  # every noisy case's rows: K draws of seed 0, run_batch(seed=0)'s keys
        _same_keys(caught["paper"][a:b], engine.seed_keys(0, b - a))
    assert any(b - a == K for _, a, b in spans)
