"""One Monte Carlo key rule (:func:`jaxtvfc.noise.draw_key`): every command that runs K draws of one
scenario with seed s runs the same K noise streams, so their rows are the same numbers.

Compared row by row, exactly (the same kernel inputs give the same bits): ``engine.run_batch`` with
``seed = s`` over K draws, and ``jaxtvfc sweep`` of a spec with ``seeds = K``, ``seed = s`` and no
axis, under both noise modes (a one-variant sweep's draw d is variant 0's: :math:`k_{d,0}`).
The rule itself (threefry of the counter (v, d), ``fold_in`` at v = 0) is tests/test_noise.py's.
"""

from __future__ import annotations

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
