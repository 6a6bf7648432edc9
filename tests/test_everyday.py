"""The everyday path (issue 20): what a new user runs never breaks or misleads.

Every test goes through the public path a user takes (``jaxtvfc.cli.main([...])`` in-process, or a
real ``jaxtvfc`` process where signals are under test), on the suite's one scenario file
(``tests.test_sweep_cli.BASE``):

* a sweep applies exactly ``jaxtvfc run``'s sanity rules to every variant: it refuses what ``run``
  refuses (naming the variant and its keys) and warns once per spec, in ``run``'s words, for what
  ``run`` warns about;
* a second Ctrl-C (and SIGTERM) leaves no manifest session ``"running"`` (slow: real signals);
* the run_info files that hold timings beside committed results are gitignored;
* messages that help: "did you mean", the sections an override may name (``sweep`` included), a
  comma list pointing at ``[[sweep.grid]]``; help texts state the real defaults.

Size refusals from the counts (before any variant is built, in bounded memory):
``tests/test_reliability.py`` (its table of malformed inputs); the final line's real chunk sizes:
``tests/test_sweep_cli.py`` and ``tests/test_sweep_run.py``; the result files of the sensitivity
tools holding no timing (their wall time in a gitignored ``*.run_info.json``): ``tests/test_cli.py``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from jaxtvfc.cli import main
from tests.helpers import default_sigint
from tests.test_sweep_cli import BASE, write_sweep

REPO = Path(__file__).resolve().parents[1]


def _spec(tmp_path: Path, body: str, name: str = "t") -> Path:
    return write_sweep(tmp_path, f'[sweep]\nname = "{name}"\nbase = "base.toml"\n{body}')


def _errors(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("ERROR: ")]


# --- one validation path -------------------------------------------------------------------------


def test_sweep_refuses_what_run_refuses_naming_the_variant(tmp_path, capsys):
    """A metrics window that holds no step of a variant's run: ``run`` refuses the scenario, the
    sweep refuses the spec with the same rule, naming the variant and its keys (it used to run and
    write restoration_window = 0 for every row)."""
    spec = _spec(tmp_path, '[[sweep.grid]]\nkey = "metrics.window"\nvalues = [[0.3, 1.0], [2.0, 3.0]]\n')
    assert main(["run", str(tmp_path / "base.toml"), "metrics.window=[2.0, 3.0]", "--out", str(tmp_path / "r")]) == 2
    (run_error,) = _errors(capsys.readouterr().err)
    assert run_error.startswith("ERROR: metrics.window: [2, 3] s holds no step of the run [0, 1) s")
    assert main(["sweep", str(spec), "--out", str(tmp_path / "s")]) == 2
    (sweep_error,) = _errors(capsys.readouterr().err)
    assert sweep_error.startswith("ERROR: sweep.grid[0]: metrics.window: variant 1 (metrics.window = [2.0, 3.0]): ")
    assert sweep_error.endswith(run_error.split("ERROR: metrics.window: ")[1])  # the same rule, word for word
    assert not (tmp_path / "r").exists() and not (tmp_path / "s").exists()


def test_sweep_refuses_an_attack_that_never_acts_in_one_variant(tmp_path, capsys):
    spec = _spec(tmp_path, '[[sweep.zip]]\nkeys = ["attack[0].t_start", "attack[0].t_end"]\n'
                           'values = [[0.3, 0.8], [1.5, 1.9]]\n')
    assert main(["sweep", str(spec), "--dry-run"]) == 2
    (err,) = _errors(capsys.readouterr().err)
    assert err.startswith("ERROR: sweep.zip[0]: attack[0].t_start: variant 1 (attack[0].t_start = 1.5, "
                          "attack[0].t_end = 1.9): the attack window [1.5, 1.9) s holds no step of the run"), err
    assert "the attack would never act" in err


def test_sweep_warns_once_in_runs_words(tmp_path, capsys):
    """Three of six variants have a metrics window reaching past the end: one warning for the
    spec, ``run``'s text (``jaxtvfc.resources.check_run``, what ``run`` prints before compiling)
    with the count and the first such variant."""
    from jaxtvfc import load_scenario, resources

    spec = _spec(tmp_path, 'seeds = 2\n[[sweep.grid]]\nkey = "gains.kappa_g"\nvalues = [0.5, 1.0, 2.0]\n'
                           '[[sweep.grid]]\nkey = "metrics.window"\nvalues = [[0.3, 1.0], [0.3, 2.0]]\n')
    (tmp_path / "one.toml").write_text(BASE.replace("window = [0.3, 1.0]", "window = [0.3, 2.0]"))
    sc = load_scenario(tmp_path / "one.toml")
    _, (run_warning,) = resources.check_run(sc.config, sc.params, record_every=sc.config.record_every,
                                            record_field="scenario.record_every", timeseries=True)
    assert main(["sweep", str(spec), "--dry-run", "--no-time"]) == 0
    cap = capsys.readouterr()
    assert cap.err == (f"WARNING: {run_warning} (in 3 of 6 variants; the first: variant 1 (gains.kappa_g = 0.5, "
                       "metrics.window = [0.3, 2.0]))\n"), cap.err
    assert run_warning.startswith("metrics.window [0.3, 2] s reaches outside the run [0, 1] s")
    assert "variants: 6 x 2 draw(s) = 12 runs" in cap.out


# --- interruptions ---------------------------------------------------------------------------------


def _wait_for(path: Path, text: str, proc, timeout: float = 600) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if path.exists() and text in path.read_text():
            return
        if proc.poll() is not None:
            raise AssertionError(proc.stderr.read()[-3000:])
        time.sleep(0.05)
    raise AssertionError(f"{path} never held {text!r}")


@pytest.mark.slow  # real processes under real signals
@pytest.mark.parametrize("signals", [(signal.SIGINT, signal.SIGINT), (signal.SIGTERM,)], ids=["ctrl_c_twice", "sigterm"])
def test_a_hard_stop_leaves_no_session_running(tmp_path, signals):
    """The second Ctrl-C (and SIGTERM) stop the process at once, inside the first chunk's compile;
    the manifest's session must say so rather than stay ``"running"`` forever."""
    spec = _spec(tmp_path, '[[sweep.grid]]\nkey = "gains.kappa_g"\nvalues = [0.5, 1.0, 2.0, 4.0]\n')
    out = tmp_path / "out"
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAXTVFC_ENGINE="soa")  # the scalarized kernel's compile: seconds
    proc = subprocess.Popen([sys.executable, "-m", "jaxtvfc", "sweep", str(spec), "--out", str(out), "--chunk-size",
                             "1", "--quiet"], cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, preexec_fn=default_sigint)
    _wait_for(out / "manifest.json", '"running"', proc)
    time.sleep(1.0)  # into the first chunk (its compile)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stderr.readline, "")), daemon=True)
    reader.start()
    for n, sig in enumerate(signals):
        proc.send_signal(sig)
        t0 = time.monotonic()  # the next signal only once this one was handled (else the two coalesce)
        while n + 1 < len(signals) and not any("Ctrl-C again" in line for line in lines) and time.monotonic() - t0 < 120:
            time.sleep(0.02)
    proc.wait(timeout=300)
    reader.join(timeout=60)
    proc.stderr.close()
    err = "".join(lines)
    assert proc.returncode == (130 if signals[0] == signal.SIGINT else 143), err
    assert "Traceback" not in err
    if len(signals) == 2:
        assert "stopped; the chunk in progress is dropped" in err, err  # the hard stop, not the graceful one
    session = json.loads((out / "manifest.json").read_text())["sessions"][-1]
    assert session["status"] == "interrupted" and session["ended"], session
    assert "resume with" in err.lower(), err


# --- documented commands leave committed files alone -------------------------------------------------


def test_committed_timings_are_gitignored():
    """The run_info files that hold timings beside committed results never show in git status."""
    paths = ["results/sensitivity/study.run_info.json", "results/sensitivity/sobol.run_info.json",
             "results/sensitivity/attack_search.run_info.json", "results/studies/run_info.json",
             "results/detectors/run_info.json"]
    proc = subprocess.run(["git", "check-ignore", *paths], cwd=REPO, capture_output=True, text=True)
    if proc.returncode == 128:
        pytest.skip("not a git checkout")
    assert proc.stdout.split() == paths


# --- messages that help --------------------------------------------------------------------------------


def test_messages_suggest_and_point_at_the_sweep(tmp_path, capsys):
    spec = _spec(tmp_path, '[[sweep.grid]]\nkey = "gains.kappa_g"\nvalues = [0.5, 1.0]\n')
    (tmp_path / "typo.toml").write_text("[gains]\nkapa_g = 1.0\n")
    (tmp_path / "typo_section.toml").write_text("[gain]\nkappa_g = 1.0\n")
    cases = [
        (["run", str(tmp_path / "typo.toml"), "--out", str(tmp_path / "o")], "gains.kapa_g", "did you mean 'kappa_g'?"),
        (["run", str(tmp_path / "typo_section.toml"), "--out", str(tmp_path / "o")], "gain", "did you mean 'gains'?"),
        (["sweep", str(spec), "gains.kapa_f=2", "--dry-run"], "gains.kapa_f", "did you mean 'gains.kappa_f'?"),
        (["sweep", str(spec), "sweeep.seeds=2", "--dry-run"], "sweeep.seeds", "did you mean 'sweep'?"),
        (["sweep", str(spec), "sweep.sedes=2", "--dry-run"], "sweep.sedes", "did you mean 'sweep.seeds'?"),
        (["run", str(tmp_path / "base.toml"), "gains.kappa_f=1,2", "--out", str(tmp_path / "o")], "gains.kappa_f",
         '[[sweep.grid]] key = "gains.kappa_f", values = [1, 2]'),
        (["sobol", str(tmp_path / "base.toml"), "--vary", "gains.kappa_g=1.2:0.4", "--out", str(tmp_path / "o")],
         "--vary", "did you mean gains.kappa_g=0.4:1.2?"),
    ]
    for argv, field, hint in cases:
        assert main(argv) == 2, argv
        (err,) = _errors(capsys.readouterr().err)
        assert err.startswith(f"ERROR: {field}: ") and hint in err, (argv, err)
    assert main(["sweep", str(spec), "bogus.x=1", "--dry-run"]) == 2
    (err,) = _errors(capsys.readouterr().err)
    assert err.rstrip().endswith(", sweep"), err  # the sections an override of a spec may name


def test_help_states_the_real_device_default(capsys):
    with pytest.raises(SystemExit):
        main(["sweep", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default 1)" not in text
    assert "default: every local device" in text


def test_sobol_confidence_intervals_are_reproducible():
    """SALib 1.6 leaves its bootstrap unseeded for seed 0 (``if seed:``): ``sobol`` reran to other
    ``S1_conf``/``ST_conf`` bytes every time. Through the documented call, twice with seed 0."""
    import jax.numpy as jnp
    import numpy as np

    from jaxtvfc.sensitivity import sobol

    problem = dict(num_vars=3, names=["a", "b", "c"], bounds=[[0.0, 1.0]] * 3)
    f = lambda x: 2 * x[0] + x[1] + 0 * x[2]  # noqa: E731
    runs = [sobol.sobol_indices(problem, f, 64, seed=0, dtype=jnp.float64)[0] for _ in range(2)]
    for name in ("S1", "S1_conf", "ST", "ST_conf"):
        np.testing.assert_array_equal(runs[0][name], runs[1][name])
