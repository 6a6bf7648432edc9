"""The everyday path (issue 20): what a new user runs never breaks or misleads.

Every test goes through the public path a user takes (``jaxtvfc.cli.main([...])`` in-process, or a
real ``jaxtvfc`` process where signals are under test):

* a sweep applies exactly ``jaxtvfc run``'s sanity rules to every variant: it refuses what ``run``
  refuses (naming the variant and its keys) and warns once per spec for what ``run`` warns about;
  run on both engines (``JAXTVFC_ENGINE=soa`` forces the scalarized one), with the final line
  stating the real chunk sizes;
* size refusals come from the counts, before any variant is built, in bounded memory;
* a second Ctrl-C (and SIGTERM) leaves no manifest session ``"running"``;
* ``sensitivity --json`` writes the same bytes when rerun (its wall time goes to a gitignored
  ``*.run_info.json``);
* messages that help: "did you mean", the sections an override may name (``sweep`` included), a
  comma list pointing at ``[[sweep.grid]]``; help texts state the real defaults.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path

import pytest

from jaxtvfc.cli import main
from tests.helpers import default_sigint

REPO = Path(__file__).resolve().parents[1]

BASE = """
[scenario]
n_agents = 4
duration = 0.3
mode = "cl_gain"
record_every = 0
[metrics]
window = [0.1, 0.3]
[tuning]
t_tune = 0.1
[[attack]]
agent = 1
bias = [-1.0, -1.0]
t_start = 0.02
"""


def _spec(tmp_path: Path, body: str, name: str = "t") -> Path:
    (tmp_path / "scenario.toml").write_text(BASE)
    path = tmp_path / f"{name}.toml"
    path.write_text(f'[sweep]\nname = "{name}"\nbase = "scenario.toml"\n{body}')
    return path


def _errors(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("ERROR: ")]


# --- one validation path -------------------------------------------------------------------------


def test_sweep_refuses_what_run_refuses_naming_the_variant(tmp_path, capsys):
    """A metrics window that holds no step of a variant's run: ``run`` refuses the scenario, the
    sweep refuses the spec with the same rule, naming the variant and its keys (it used to run and
    write restoration_window = 0 for every row)."""
    spec = _spec(tmp_path, '[[sweep.grid]]\nkey = "scenario.duration"\nvalues = [0.3, 0.05]\n')
    assert main(["run", str(tmp_path / "scenario.toml"), "scenario.duration=0.05", "--out", str(tmp_path / "r")]) == 2
    (run_error,) = _errors(capsys.readouterr().err)
    assert run_error.startswith("ERROR: metrics.window: ")
    assert main(["sweep", str(spec), "--out", str(tmp_path / "s")]) == 2
    (sweep_error,) = _errors(capsys.readouterr().err)
    assert sweep_error.startswith("ERROR: sweep.grid[0]: metrics.window: variant 1 (scenario.duration = 0.05): ")
    assert run_error.split("ERROR: metrics.window: ")[1] in sweep_error  # the same rule, word for word
    assert not (tmp_path / "s").exists() or not any((tmp_path / "s").iterdir())


def test_sweep_refuses_an_attack_that_never_acts_in_one_variant(tmp_path, capsys):
    spec = _spec(tmp_path, '[[sweep.zip]]\nkeys = ["attack[0].t_start", "attack[0].t_end"]\n'
                           'values = [[0.1, 0.2], [0.5, 0.9]]\n')
    assert main(["sweep", str(spec), "--dry-run"]) == 2
    (err,) = _errors(capsys.readouterr().err)
    assert "attack[0].t_start: variant 1 (attack[0].t_start = 0.5, attack[0].t_end = 0.9)" in err, err
    assert "the attack would never act" in err


@pytest.mark.slow  # 40 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("engine", ["auto", "soa"])
def test_sweep_warns_once_like_run_and_states_its_chunk_sizes(tmp_path, capsys, monkeypatch, engine):
    """Three of six variants have a metrics window reaching past the end: one warning for the
    spec (``run``'s text, with the count), the sweep runs, and the final line names the real
    chunk sizes (4 and 2 runs: six variants per draw at --chunk-size 4)."""
    if engine != "auto":
        monkeypatch.setenv("JAXTVFC_ENGINE", engine)
    spec = _spec(tmp_path, 'seeds = 2\n[[sweep.grid]]\nkey = "gains.kappa_g"\nvalues = [0.5, 1.0, 2.0]\n'
                           '[[sweep.grid]]\nkey = "metrics.window"\nvalues = [[0.1, 0.3], [0.1, 0.6]]\n')
    (tmp_path / "one.toml").write_text(BASE.replace("window = [0.1, 0.3]", "window = [0.1, 0.6]"))
    assert main(["run", str(tmp_path / "one.toml"), "--out", str(tmp_path / "r"), "--record-every", "0"]) == 0
    run_warning = [line for line in capsys.readouterr().err.splitlines() if line.startswith("WARNING: metrics")]
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), "--chunk-size", "4", "--quiet"]) == 0
    cap = capsys.readouterr()
    warnings = [line for line in cap.err.splitlines() if line.startswith("WARNING: ")]
    assert len(warnings) == 1, cap.err
    assert run_warning[0] in warnings[0] and "(in 3 of 6 variants; the first: variant 1 (" in warnings[0]
    assert "12 rows" in cap.out and "chunks of 2 and 4 runs" in cap.out, cap.out
    assert "chunk size 16384" not in cap.out


# --- sizes from the counts -------------------------------------------------------------------------


def _values(n: int, scale: float) -> str:
    return "[" + ", ".join(f"{scale * (i + 1):g}" for i in range(n)) + "]"


@pytest.mark.slow  # 20 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("case, argv, field", [
    ("issue", ["--dry-run"], "sweep.grid[0]"),  # 10^4 x 10^3 values x 100 seeds
    ("rows", ["--dry-run"], "sweep.grid[0]"),  # 1,000 x 900 values x 100 seeds: beyond the machine
    ("budget", ["--memory", "64MiB"], "sweep.seeds"),  # 100 x 100 values x 100 seeds: beyond --memory
])
def test_size_refusals_come_from_the_counts_in_bounded_memory(tmp_path, capsys, case, argv, field):
    n1, n2 = {"issue": (10_000, 1000), "rows": (1000, 900), "budget": (100, 100)}[case]
    spec = _spec(tmp_path, "seeds = 100\n"
                           f'[[sweep.grid]]\nkey = "gains.kappa_g"\nvalues = {_values(n1, 1 / n1)}\n'
                           f'[[sweep.grid]]\nkey = "gains.kappa_f"\nvalues = {_values(n2, 1 / n2)}\n')
    tracemalloc.start()
    try:
        code = main(["sweep", str(spec), *argv, "--out", str(tmp_path / "out")])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert code == 2
    (err,) = _errors(capsys.readouterr().err)
    assert err.startswith(f"ERROR: {field}: "), err
    assert peak < 2**30, peak  # far below: no variant, index or table was built
    assert "runs fit" in err or "points is more than" in err, err
    assert not (tmp_path / "out").exists()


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


@pytest.mark.slow  # 12 s in the measured default run: out of the few-minute suite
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


@pytest.mark.slow  # 38 s in the measured default run: out of the few-minute suite
def test_sensitivity_json_is_byte_identical_when_rerun(tmp_path, capsys):
    """The README's ``sensitivity ... --json FILE --plot FILE`` as a regeneration command: the
    second run writes the same bytes; the wall time is printed and kept in FILE's run_info."""
    (tmp_path / "scenario.toml").write_text(BASE)
    j, png = tmp_path / "res" / "study.json", tmp_path / "res" / "study.png"
    argv = ["sensitivity", str(tmp_path / "scenario.toml"), "--wrt", "gains.kappa_g", "--json", str(j),
            "--plot", str(png)]
    assert main(argv) == 0
    first = j.read_bytes(), png.read_bytes()
    assert main(argv) == 0
    assert (j.read_bytes(), png.read_bytes()) == first
    assert "wall_s" not in json.loads(first[0])
    info = json.loads((tmp_path / "res" / "study.run_info.json").read_text())
    assert info["command"] == "sensitivity" and info["wall_s"] > 0
    assert " s" in capsys.readouterr().out  # the time is still printed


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
        (["run", str(tmp_path / "scenario.toml"), "gains.kappa_f=1,2", "--out", str(tmp_path / "o")], "gains.kappa_f",
         '[[sweep.grid]] key = "gains.kappa_f", values = [1, 2]'),
        (["sobol", str(tmp_path / "scenario.toml"), "--vary", "gains.kappa_g=1.2:0.4", "--out", str(tmp_path / "o")],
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
