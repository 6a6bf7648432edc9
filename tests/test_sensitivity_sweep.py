"""``jaxtvfc sensitivity``, both forms (:mod:`jaxtvfc.sensitivity.sweep_form` for a sweep spec).

The objective is ``restoration_window``, which the simulator's Summary also reports, so every
number can be checked against ``jaxtvfc.simulate`` (its kernels compiled once for the suite).

The sweep form runs once per module through :func:`jaxtvfc.cli.main` on the suite's one sweep
(``tests.test_sweep_cli.SPEC``: 12 variants x 2 draws of BASE), in chunks of 5 (a draw's last chunk
padded): at every row ``J`` is the plain sweep's ``restoration_window`` of that row (the same run);
at rows of both draws and both ends of the table the derivatives are the central differences of
``jaxtvfc.simulate`` of the row's variant under the row's key. The run
directory reads like a sweep's (``table``, ``heatmap``); resume; bad input exits 2.

The scenario form (``sensitivity FILE``: ``jaxtvfc.cli.sensitivity.sensitivity_report``) is the
local part of ``jaxtvfc sobol``, whose elasticities ``tests/test_cli.py`` checks against the
simulator's central differences (one more compile of the closed loop's ``jacfwd`` per command).
"""

from __future__ import annotations

import copy
import json
import signal
import subprocess
import sys
import textwrap
import time

import jax.random as jr
import numpy as np
import pandas as pd
import pytest

import jaxtvfc
from jaxtvfc import cli
from jaxtvfc.scenario import build_scenario
from jaxtvfc.sensitivity import sweep_form as gradients
import jaxtvfc.sweep as specmod
from jaxtvfc.sweep.session import Interrupted
from tests.helpers import default_sigint
from tests.test_session import crash_mid_write, sessions, sigint_mid_chunk, sigint_to_main  # noqa: F401  (a fixture)
from tests.test_sweep_cli import write_sweep
from tests.test_sweep_run import ENV, REPO

WRT = "gains.kappa_g,gains.kappa_f,attack[0].bias"
LABELS = ["gains.kappa_g", "gains.kappa_f", "attack[0].bias[0]", "attack[0].bias[1]"]
OBJECTIVE = "restoration_window"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sens_sweep")
    write_sweep(tmp)
    return tmp


@pytest.fixture(scope="module")
def run(files):
    """The derivative sweep, chunks of 5 rows (a draw's 12 rows: 5, 5 and 2 padded to 5). (Its
    ``--check-fd`` compiles one more kernel: the central differences here are the simulator's.)"""
    out = files / "out"
    rc = cli.main(["sensitivity", str(files / "spec.toml"), "--wrt", WRT, "--objective", OBJECTIVE,
                   "--out", str(out), "--chunk-size", "5"])
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def plain(files):
    """``jaxtvfc sweep`` of the same spec (the suite's kernel): the runs the rows describe."""
    out = files / "plain"
    assert cli.main(["sweep", str(files / "spec.toml"), "--out", str(out), "--quiet"]) == 0
    return pd.read_parquet(out / "table.parquet")


def _central_differences(doc: dict, key, h: float = 1e-5) -> np.ndarray:
    """dJ/dp of J = the simulator's restoration over the window, by central differences of
    ``jaxtvfc.simulate`` of the scenario document ``doc`` under ``key`` with one input moved by
    +-h (the inputs of WRT, in the order of LABELS)."""
    params = build_scenario(doc).params
    p0 = dict(kappa_g=float(np.max(params.kappa_g)), kappa_f=float(params.kappa_f))

    def J(which, step):
        d = copy.deepcopy(doc)
        if which in p0:
            d.setdefault("gains", {})[which] = p0[which] + step
        else:
            d["attack"][0]["bias"] = [float(b) + step * (i == which) for i, b in enumerate(d["attack"][0]["bias"])]
        return float(jaxtvfc.simulate(build_scenario(d), key, record_every=0).summary.restoration_window)

    return np.asarray([(J(w, h) - J(w, -h)) / (2 * h) for w in ("kappa_g", "kappa_f", 0, 1)])


def test_table_has_the_sweep_columns_then_the_derivatives(run, plain):
    table = pd.read_parquet(run / "table.parquet")
    assert list(table.columns) == (list(plain.columns) + ["J"] + [f"dJ/d{x}" for x in LABELS]
                                   + [f"elasticity/{x}" for x in LABELS] + [f"p/{x}" for x in LABELS])
    assert len(table) == 24 and table[["variant", "draw"]].drop_duplicates().shape[0] == 24
    # p is the grid point's value: the derivative is taken there
    np.testing.assert_array_equal(table["p/gains.kappa_g"], table["gains.kappa_g"])
    np.testing.assert_array_equal(table["p/gains.kappa_f"], table["gains.kappa_f"])
    bias = np.array([json.loads(b) for b in table["attack[0].bias"]], float)
    np.testing.assert_array_equal(table[["p/attack[0].bias[0]", "p/attack[0].bias[1]"]].to_numpy(), bias)
    for x in LABELS:
        e = table[f"dJ/d{x}"] * table[f"p/{x}"] / table["J"]
        np.testing.assert_allclose(table[f"elasticity/{x}"], e, rtol=1e-14, err_msg=x)
    m = json.loads((run / "manifest.json").read_text())
    assert m["kind"] == "sensitivity" and m["sensitivity"]["mode"] == "forward"
    assert m["sensitivity"]["checkpoint"] is None and m["sensitivity"]["inputs"] == LABELS
    starts = [0, 5, 10, 12, 17, 22]
    assert m["chunks"] == [dict(index=i, group=0, start=a, stop=min(a + 5, 12 * (a // 12 + 1)))
                           for i, a in enumerate(starts)]


def test_derivatives_are_central_differences_of_the_simulator(run, files):
    """Rows (v, d) at both ends of the table and in a padded chunk: dJ/dp is the central difference
    of ``jaxtvfc.simulate`` of the variant's own scenario under the sweep's key fold_in(key(seed), d)."""
    table = pd.read_parquet(run / "table.parquet").set_index(["variant", "draw"])
    spec = specmod.load_spec(files / "spec.toml")
    idx = specmod.point_indices(spec)
    m = json.loads((run / "manifest.json").read_text())
    assert m["sensitivity"]["fd"] is None and not (run / "fd.parquet").exists()  # no --check-fd
    for v, d in ((0, 1), (5, 0), (11, 1)):  # variant 11 of a draw: the padded chunk's second row
        doc = specmod.variant_document(spec, tuple(int(i) for i in idx[v]))
        fd = _central_differences(doc, jr.fold_in(jr.key(spec.seed), d))
        got = table.loc[(v, d), [f"dJ/d{x}" for x in LABELS]].to_numpy(float)
        np.testing.assert_allclose(got, fd, rtol=1e-5, atol=1e-7, err_msg=f"variant {v}, draw {d}")


def test_rows_are_the_runs_of_the_sweep(run, plain):
    """The metric columns equal ``jaxtvfc sweep``'s table of the same spec (its fast kernel, the
    same noise key per draw), and so does J: each row is the run the sweep's row describes."""
    table = pd.read_parquet(run / "table.parquet")
    pd.testing.assert_frame_equal(table[list(plain.columns)], plain, check_exact=False, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(table["J"], plain["restoration_window"], rtol=1e-12)
    assert table.groupby("variant")["J"].nunique().min() == 2 and table["J"].nunique() == 24  # noise on


def test_heatmap_and_table_read_the_run(run, tmp_path, capsys):
    from jaxtvfc.views import figure, heatmap

    fig, _ = heatmap.heatmap_run(run, x="gains.kappa_g", y="attack[0].bias", metric="dJ/dgains.kappa_f",
                                     path=tmp_path / "k")
    try:
        mesh = fig.axes[0].collections[0]
        lo, hi = mesh.get_clim()
        assert mesh.get_cmap().name == "RdBu_r" and lo == -hi  # diverging, centred on 0
        assert fig.axes[-1].get_ylabel() == "dJ/d gains.kappa_f [s]"  # restoration is in s, kappa_f dimensionless
        table = pd.read_parquet(run / "table.parquet")
        expect = table.groupby(["attack[0].bias", "gains.kappa_g"])["dJ/dgains.kappa_f"].mean().unstack()
        np.testing.assert_allclose(np.asarray(mesh.get_array()).reshape(expect.shape), expect, rtol=1e-12)
    finally:
        figure.close(fig)
    capsys.readouterr()
    assert cli.main(["table", str(run), "--by", "gains.kappa_g"]) == 0
    head = capsys.readouterr().out.splitlines()[0]
    assert " J_mean " in head and "dJ/dgains.kappa_f_mean" in head and "elasticity/gains.kappa_g_ci_low" in head


def test_rerun_resumes_and_other_runs_are_refused(run, files, capsys):
    spec = str(files / "spec.toml")
    capsys.readouterr()
    assert cli.main(["sensitivity", spec, "--wrt", WRT, "--objective", OBJECTIVE, "--out", str(run)]) == 0
    assert "0 chunk(s) run, 6 already done" in capsys.readouterr().out
    assert cli.main(["sensitivity", spec, "--wrt", WRT, "--objective", "mean_error", "--out", str(run)]) == 2
    assert "another sensitivity run" in capsys.readouterr().err
    assert cli.main(["sweep", spec, "--out", str(run)]) == 2  # a plain sweep never mixes into it
    assert "another sweep" in capsys.readouterr().err


def test_interrupted_run_resumes_to_the_same_table(run, files, tmp_path):
    spec = specmod.load_spec(files / "spec.toml")
    out = tmp_path / "part"
    with pytest.raises(Interrupted):
        gradients.run_gradients(spec, out, WRT.split(","), OBJECTIVE, chunk_size=5, max_chunks=4)
    res = gradients.run_gradients(spec, out, WRT.split(","), OBJECTIVE)
    assert (res.ran, res.skipped) == (2, 4)
    pd.testing.assert_frame_equal(res.table, pd.read_parquet(run / "table.parquet"), check_exact=True)


def _resumable(files):
    spec = specmod.load_spec(files / "spec.toml")
    return lambda out: gradients.run_gradients(spec, out, WRT.split(","), OBJECTIVE, chunk_size=5)


@pytest.mark.usefixtures("sigint_to_main")
def test_sigint_mid_chunk_then_resume_is_byte_identical(run, files, tmp_path, monkeypatch):
    """The sweep's interrupt rule, under a real SIGINT, for the sensitivity sweep (tests/test_session.py)."""
    sigint_mid_chunk(_resumable(files), gradients, "_run_chunk", 6, run, tmp_path / "out", monkeypatch)


def test_a_crash_mid_write_loses_nothing(run, files, tmp_path, monkeypatch):
    """A full disk while a chunk file is written, a torn file, a killed writer's temporary (tests/test_session.py)."""
    crash_mid_write(_resumable(files), 6, run, tmp_path / "out", monkeypatch)


_PAUSED_SENSITIVITY = """
import sys, time
import jaxtvfc.sensitivity.sweep_form as sf
run_chunk = sf._run_chunk
sf._run_chunk = lambda *a, **k: time.sleep(0.4) or run_chunk(*a, **k)
from jaxtvfc.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.slow  # a real process under Ctrl-C
def test_ctrl_c_to_the_sensitivity_command_then_resume(run, files, tmp_path):
    """``jaxtvfc sensitivity SPEC`` under one SIGINT: the chunk in progress finishes, exit 130 with
    the resume line, the session ``interrupted``; the resumed table is byte-identical."""
    out = tmp_path / "out"
    args = ["sensitivity", str(files / "spec.toml"), "--wrt", WRT, "--objective", OBJECTIVE, "--chunk-size", "5",
            "--out", str(out)]
    proc = subprocess.Popen([sys.executable, "-c", _PAUSED_SENSITIVITY, *args], cwd=REPO, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint)
    t0 = time.monotonic()
    while not ((out / "chunks").is_dir() and any((out / "chunks").glob("chunk-*.parquet"))):
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.monotonic() - t0 < 300, "no chunk within the timeout"
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "Resume with: jaxtvfc sensitivity" in err and "Traceback" not in err, err
    last = sessions(out)[-1]
    assert last["status"] == "interrupted" and 1 <= last["ran"] < 6
    res = _resumable(files)(out)
    assert res.skipped == last["ran"]
    assert (out / "table.parquet").read_bytes() == (run / "table.parquet").read_bytes()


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


def test_hash_noise_is_refused_by_the_derivative_sweep(files, tmp_path, capsys):
    """``hash`` is a spec's noise like the others (the one vocabulary), but it has no one-scenario
    form: the derivative sweep refuses it, naming the modes it takes. (The engine's hash draws:
    ``tests/test_noise.py``; the sweep's per-row keys: ``tests/test_sweep_run.py``.)"""
    rc = cli.main(["sensitivity", str(files / "spec.toml"), "sweep.noise=\"hash\"", "--wrt", "gains.kappa_g",
                   "--objective", OBJECTIVE, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("ERROR: sweep.noise: ") and "common, independent" in err, err
    assert not (tmp_path / "o").exists()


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
