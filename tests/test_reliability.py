"""Reliability (issue 9): no traceback, no hang, no silent nonsense, nothing lost.

* A table of malformed inputs (scenario files, flags, output paths, resource bombs, sweeps,
  sensitivity, Sobol and the attack search): each is refused with exit 2 and
  ``ERROR: <field>: ...`` naming the field, without a traceback, leaving the output directory
  empty or absent; the size refusals come from the counts, in bounded memory. All cases run
  through the real entry point (:func:`jaxtvfc.cli.main`) in one interpreter (one JAX import for
  all, isolated from this process).
* Sanity warnings, the caps of the Python API, ``--memory`` sizes, the machine's memory under a
  cgroup limit.
* ``jaxtvfc run`` interrupted by Ctrl-C: one line and exit 130 (slow: a real process).
* ``jaxtvfc paper --quick`` (slow): one uninterrupted reference run (session fixture) against a run
  that is interrupted with SIGINT after its first group, killed with SIGKILL after a later one, and
  resumed: every output but ``run_info.json`` is byte-identical (tables, report, PNG, PDF), which
  also shows that two runs write the same bytes.
* The compile cache is keyed by the CPU: an entry written under one CPU key is read back under it,
  and another CPU's key is another directory.

``jaxtvfc run``'s outputs (``record_every = 0``, ``metrics.json`` against the API, ``run_info.json``
last), ``--version`` and the console script as a real process: ``tests/test_cli.py``.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from tests.helpers import default_sigint

REPO = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, JAX_PLATFORMS="cpu")
ENV.pop("JAXTVFC_XLA_CACHE", None)

# ----------------------------------------------------------------------------------------------
# The table of malformed inputs
# ----------------------------------------------------------------------------------------------

ATTACK = '[[attack]]\nagent = 1\nkind = "additive"\nbias = [-2.0, -2.0]\n'
SHORT = '[scenario]\nduration = 2.0\n[metrics]\nwindow = [0.5, 2.0]\n'


def _kf(n):
    return "[formation]\nkeyframes = [" + ", ".join(f'{{shape = "hexagon", reach = {i}.0, leave = {i}.5}}'
                                                    for i in range(n)) + "]\n"


def _wp(n):
    return ('[trajectory]\nkind = "keyframes"\nwaypoints = [' + ", ".join(f"[{i}.0, 0.0]" for i in range(n))
            + "]\ntimes = [" + ", ".join(f"{i}.0" for i in range(n)) + "]\n")


# (id, scenario file text (None: no file written; bytes: raw), extra argv, the field the error names)
FILE_CASES = [
    # resource bombs
    ("duration_1e9", "[scenario]\nduration = 1e9\n", [], "scenario.duration"),
    ("dt_1e-9", "[scenario]\ndt = 1e-9\n", [], "scenario.dt"),
    ("duration_dt_overflow", "[scenario]\nduration = 1e300\ndt = 1e-300\n", [], "scenario.d"),
    ("steps_just_over_cap", "[scenario]\nduration = 100001.0\n", [], "scenario.duration"),
    ("agents_1e5", "[scenario]\nn_agents = 100000\n", [], "scenario.n_agents"),
    ("agents_1e12", "[scenario]\nn_agents = 1000000000000\n", [], "scenario.n_agents"),
    ("agents_complete_3000", '[scenario]\nn_agents = 3000\n[graph]\nkind = "complete"\n', [], "scenario.n_agents"),
    ("latency_1e9", "[realism]\nlatency_steps = 1000000000\n", [], "realism.latency_steps"),
    ("latency_run_length", "[scenario]\nduration = 10.0\n[metrics]\nwindow = [1.0, 10.0]\n[realism]\nlatency_steps = 1000\n",
     [], "realism.latency_steps"),
    ("keyframes_100", _kf(100), [], "formation.keyframes"),
    ("waypoints_100", _wp(100), [], "trajectory.waypoints"),
    ("record_every_1e12", "[scenario]\nrecord_every = 1000000000000\n", [], "scenario.record_every"),
    ("record_every_beyond_steps", "[scenario]\nrecord_every = 7000\n", [], "scenario.record_every"),
    ("memory_bomb_recording", "[scenario]\nduration = 100000.0\nrecord_every = 1\n", [], "scenario.record_every"),
    ("memory_budget_recording", "[scenario]\nduration = 2000.0\nrecord_every = 1\n", ["--memory", "600MiB"],
     "scenario.record_every"),
    # valid on their own, but a mistake (refused)
    ("attack_after_run", ATTACK + "t_start = 100.0\n", [], "attack[0].t_start"),
    ("attack_before_run", ATTACK + "t_start = -10.0\nt_end = -5.0\n", [], "attack[0].t_end"),
    ("attack_between_steps", SHORT + ATTACK + "t_start = 1.001\nt_end = 1.002\n", [], "attack[0].t_start"),
    ("second_attack_after_run", ATTACK + "t_start = 20.0\n[[attack]]\nagent = 2\nbias = [1.0, 1.0]\nt_start = 61.0\n",
     [], "attack[1].t_start"),
    ("window_after_run", "[metrics]\nwindow = [100.0, 200.0]\n", [], "metrics.window"),
    ("window_before_run", "[metrics]\nwindow = [-10.0, -1.0]\n", [], "metrics.window"),
    ("default_window_short_run", "[scenario]\nduration = 10.0\n", [], "metrics.window"),
    ("sense_every_run_length", SHORT + "[realism]\nsense_every = 200\n", [], "realism.sense_every"),
    ("command_every_run_length", SHORT + "[realism]\ncommand_every = 500\n", [], "realism.command_every"),
    # declared bounds and forms
    ("agents_2", "[scenario]\nn_agents = 2\n", [], "scenario.n_agents"),
    ("agents_float", "[scenario]\nn_agents = 6.0\n", [], "scenario.n_agents"),
    ("dim_4", "[scenario]\ndim = 4\n", [], "scenario.dim"),
    ("duration_negative", "[scenario]\nduration = -1.0\n", [], "scenario.duration"),
    ("duration_nan", "[scenario]\nduration = nan\n", [], "scenario.duration"),
    ("dt_string", '[scenario]\ndt = "0.01"\n', [], "scenario.dt"),
    ("dt_longer_than_run", "[scenario]\nduration = 1.0\ndt = 2.0\n", [], "scenario.duration"),
    ("record_every_negative", "[scenario]\nrecord_every = -1\n", [], "scenario.record_every"),
    ("latency_negative", "[realism]\nlatency_steps = -1\n", [], "realism.latency_steps"),
    ("command_every_zero", "[realism]\ncommand_every = 0\n", [], "realism.command_every"),
    ("mode_unknown", '[scenario]\nmode = "bogus"\n', [], "scenario.mode"),
    ("seed_negative", "[scenario]\nseed = -1\n", [], "scenario.seed"),
    ("kappa_f_negative", "[gains]\nkappa_f = -1.0\n", [], "gains.kappa_f"),
    ("kappa_f_inf", "[gains]\nkappa_f = inf\n", [], "gains.kappa_f"),
    ("kappa_f_string", '[gains]\nkappa_f = "two"\n', [], "gains.kappa_f"),
    ("kappa_g_length", "[gains]\nkappa_g = [1.0, 2.0]\n", [], "gains.kappa_g"),
    ("noise_negative", "[noise]\ngps = -1.0\n", [], "noise.gps"),
    ("chi_zero", "[estimator]\nchi = 0.0\n", [], "estimator.chi"),
    ("R_gps_negative", "[estimator]\nR_gps = -1.0\n", [], "estimator.R_gps"),
    ("chi_beta_zero", "[tuning]\nchi_beta = 0.0\n", [], "tuning.chi_beta"),
    ("vartheta_zero", "[index]\nvartheta = 0.0\n", [], "index.vartheta"),
    ("divergence_bound_zero", "[metrics]\ndivergence_bound = 0.0\n", [], "metrics.divergence_bound"),
    ("window_reversed", "[metrics]\nwindow = [5.0, 1.0]\n", [], "metrics.window"),
    ("u_max_zero", "[realism]\nu_max = 0.0\n", [], "realism.u_max"),
    ("period_zero", "[trajectory]\nperiod = 0.0\n", [], "trajectory.period"),
    ("x0_shape", "[initial]\nx0 = [[0.0, 0.0]]\n", [], "initial.x0"),
    ("unknown_section", "[bogus]\nx = 1\n", [], "bogus"),
    ("unknown_key", "[scenario]\nbogus = 1\n", [], "scenario.bogus"),
    ("graph_kind", '[graph]\nkind = "bogus"\n', [], "graph.kind"),
    ("graph_disconnected", '[graph]\nkind = "explicit"\nedges = [[1, 2], [3, 4], [5, 6]]\n', [], "graph.edges"),
    ("graph_knn_k", '[graph]\nkind = "knn"\nk = 10\n', [], "graph.k"),
    ("graph_weight_negative", "[graph]\nweights = -1.0\n", [], "graph.weights"),
    ("keyframe_shape", '[formation]\nkeyframes = [{shape = "blob"}]\n', [], "formation.keyframes[0].shape"),
    ("attack_agent_7", "[[attack]]\nagent = 7\nbias = [1.0, 1.0]\n", [], "attack[0].agent"),
    ("attack_twice", ATTACK + ATTACK, [], "attack[1].agent"),
    ("attack_kind_unknown", '[[attack]]\nagent = 1\nkind = "bogus"\n', [], "attack[0].kind"),
    ("attack_kind_neutral", '[[attack]]\nagent = 1\nkind = "hybrid"\ndelta = 1.0\n', [], "attack[0].delta"),
    ("attack_end_before_start", ATTACK + "t_start = 10.0\nt_end = 5.0\n", [], "attack[0].t_end"),
    # unreadable files
    ("toml_syntax", "[scenario\nduration = 1\n", [], "scenario.toml"),
    ("not_utf8", b"\xff\xfe\x00[scenario]", [], "scenario.toml"),
    ("missing_file", None, [], "scenario.toml"),
    # flags, checked by the same declarations as the file keys
    ("flag_seed_negative", "", ["--seed", "-1"], "--seed"),
    ("flag_seed_2_64", "", ["--seed", str(2**64)], "--seed"),
    ("flag_seed_text", "", ["--seed", "abc"], "--seed"),
    ("flag_record_every_negative", "", ["--record-every", "-5"], "--record-every"),
    ("flag_record_every_float", "", ["--record-every", "1e3"], "--record-every"),
    ("flag_record_every_beyond", "", ["--record-every", "100000"], "--record-every"),
    ("flag_memory_text", "", ["--memory", "lots"], "--memory"),
    ("flag_memory_zero", "", ["--memory", "0"], "--memory"),
    ("flag_memory_too_small", "", ["--memory", "1MiB"], "--memory"),
    ("flag_memory_below_baseline", "", ["--memory", "100MiB"], "--memory"),
    ("flag_unknown", "", ["--bogus"], "--bogus"),
    ("flag_missing_value", "", ["--record-every"], "--record-every"),
    ("override_duration_bomb", "", ["scenario.duration=1e9"], "scenario.duration"),
    ("override_bad_value", "", ["gains.kappa_f=-1.0"], "gains.kappa_f"),
    ("override_dip_gate_negative", "", ["metrics.dip_min_depth=-0.1"], "metrics.dip_min_depth"),
    ("flag_export_decimated", "", ["--export-resmetric", "--record-every", "5"], "--export-resmetric"),
    ("flag_export_no_folder", "", ["--export-resmetric", "/nonexistent-jaxtvfc/x.json"], "--export-resmetric"),
]

# (id, argv template: {d} = the case directory, {out} = the output path; the field)
OUT_CASES = [
    ("out_is_file", ["run", "{d}/scenario.toml", "--out", "{d}/afile"], "--out"),
    ("out_under_file", ["run", "{d}/scenario.toml", "--out", "{d}/afile/sub"], "--out"),
    ("out_unwritable", ["run", "{d}/scenario.toml", "--out", "/proc/jaxtvfc-out"], "--out"),
    ("out_empty", ["run", "{d}/scenario.toml", "--out", ""], "--out"),
    ("out_missing", ["run", "{d}/scenario.toml"], "--out"),
    ("paper_seeds_zero", ["paper", "--quick", "--seeds", "0", "--out", "{out}"], "--seeds"),
    ("paper_seeds_negative", ["paper", "--quick", "--seeds", "-3", "--out", "{out}"], "--seeds"),
    ("paper_seeds_text", ["paper", "--seeds", "many", "--out", "{out}"], "--seeds"),
    ("paper_seeds_bomb", ["paper", "--quick", "--seeds", "1000000000", "--out", "{out}"], "--seeds"),
    ("paper_memory_text", ["paper", "--quick", "--memory", "x", "--out", "{out}"], "--memory"),
    ("paper_out_is_file", ["paper", "--quick", "--out", "{d}/afile"], "--out"),
    ("paper_quick_over_full", ["paper", "--quick", "--out", "{d}/fullrun"], "--out"),
    ("bench_out_is_file", ["bench", "--quick", "--out", "{d}/afile"], "--out"),
    ("bench_quick_over_full", ["bench", "--quick", "--out", "{d}/fullbench"], "--out"),
    ("bench_max_batch_zero", ["bench", "--quick", "--max-batch", "0", "--out", "{out}"], "--max-batch"),
    ("bench_max_batch_bomb", ["bench", "--quick", "--max-batch", "1000000000000", "--out", "{out}"], "--max-batch"),
    ("command_unknown", ["bogus"], "COMMAND"),
]

# Sweeps, sensitivity, Sobol and the attack search (issue 20): specs, overrides, flags, resources and
# resumes of an interrupted run directory. (id, files {name: text} written in the case directory, argv
# template: {d} = the case directory, {out} = the output path; the field the error names.) "{hash}"
# in a file is replaced by the spec hash of the case's spec.toml (a run directory of that spec).
_SC = "[scenario]\nduration = 1.0\n[metrics]\nwindow = [0.2, 1.0]\n" + ATTACK + "t_start = 0.3\n"
_SPEC = '[sweep]\nname = "t"\nbase = "scenario.toml"\n'
_GRID = '[[sweep.grid]]\nkey = "gains.kappa_g"\nvalues = [0.5, 1.0]\n'


def _values(n, scale=1.0):
    return "[" + ", ".join(f"{scale * (i + 1):g}" for i in range(n)) + "]"


def _manifest(**kw):
    doc = {"format": 1, "command": "sweep", "name": "t", "spec_hash": "{hash}", "precision": "float64",
           "chunk_size": 8, "chunks": [], "sessions": [{"status": "interrupted"}]}
    doc.update(kw)
    return json.dumps(doc)


SWEEP = ["sweep", "{d}/spec.toml"]
SENS = ["sensitivity", "{d}/scenario.toml"]
SOBOL = ["sobol", "{d}/scenario.toml", "--out", "{out}"]
SEARCH = ["attack-search", "{d}/scenario.toml", "--out", "{out}"]
SWEEP_CASES = [
    # malformed specs
    ("spec_unknown_key", {"spec.toml": _SPEC + "seedz = 2\n"}, SWEEP + ["--out", "{out}"], "sweep.seedz"),
    ("spec_unknown_section", {"spec.toml": _SPEC + "[swep]\nx = 1\n"}, SWEEP + ["--out", "{out}"], "swep"),
    ("spec_grid_without_key", {"spec.toml": _SPEC + "[[sweep.grid]]\nvalues = [1.0]\n"}, SWEEP + ["--out", "{out}"],
     "sweep.grid[0].key"),
    ("spec_grid_empty", {"spec.toml": _SPEC + '[[sweep.grid]]\nkey = "gains.kappa_g"\nvalues = []\n'},
     SWEEP + ["--out", "{out}"], "sweep.grid[0].values"),
    ("spec_grid_unknown_scenario_key", {"spec.toml": _SPEC + '[[sweep.grid]]\nkey = "gains.kapa_g"\nvalues = [1.0]\n'},
     SWEEP + ["--out", "{out}"], "sweep.grid[0].key"),
    ("spec_grid_value_out_of_bounds", {"spec.toml": _SPEC + '[[sweep.grid]]\nkey = "gains.kappa_g"\nvalues = [1.0, -1.0]\n'},
     SWEEP + ["--out", "{out}"], "sweep.grid[0].values[1]"),
    ("spec_zip_unequal", {"spec.toml": _SPEC + '[[sweep.zip]]\nkeys = ["gains.kappa_g", "gains.kappa_f"]\n'
                          'values = [[1.0, 0.5], [2.0]]\n'}, SWEEP + ["--out", "{out}"], "sweep.zip[0].values[1]"),
    ("spec_random_reversed", {"spec.toml": _SPEC + '[sweep.random]\nn = 4\n"gains.kappa_g" = { uniform = [2.0, 1.0] }\n'},
     SWEEP + ["--out", "{out}"], 'sweep.random."gains.kappa_g".uniform'),
    ("spec_seeds_zero", {"spec.toml": _SPEC + "seeds = 0\n"}, SWEEP + ["--out", "{out}"], "sweep.seeds"),
    ("spec_noise_unknown", {"spec.toml": _SPEC + 'noise = "crn"\n'}, SWEEP + ["--out", "{out}"], "sweep.noise"),
    ("spec_base_missing", {"spec.toml": '[sweep]\nbase = "nowhere.toml"\n'}, SWEEP + ["--out", "{out}"], "sweep.base"),
    # sizes, refused from the counts before any variant is built
    ("spec_linspace_bomb", {"spec.toml": _SPEC + '[[sweep.grid]]\nkey = "gains.kappa_g"\nlinspace = [0.1, 2.0, 1000000000]\n'},
     SWEEP + ["--dry-run"], "sweep.grid[0].linspace[2]"),
    ("spec_random_bomb", {"spec.toml": _SPEC + '[sweep.random]\nn = 1000000000\n"gains.kappa_g" = { uniform = [1.0, 2.0] }\n'},
     SWEEP + ["--dry-run"], "sweep.random.n"),
    ("spec_issue_grid_1e4_x_1e3_x_100", {"spec.toml": _SPEC + "seeds = 100\n" + '[[sweep.grid]]\nkey = "gains.kappa_g"\n'
                                         f"values = {_values(10_000, 1e-4)}\n" + '[[sweep.grid]]\nkey = "gains.kappa_f"\n'
                                         f"values = {_values(1000, 1e-3)}\n"}, SWEEP + ["--dry-run"], "sweep.grid[0]"),
    ("spec_rows_beyond_memory", {"spec.toml": _SPEC + "seeds = 100\n" + '[[sweep.grid]]\nkey = "gains.kappa_g"\n'
                                 f"values = {_values(1000, 1e-3)}\n" + '[[sweep.grid]]\nkey = "gains.kappa_f"\n'
                                 f"values = {_values(900, 1e-3)}\n"}, SWEEP + ["--dry-run"], "sweep.grid[0]"),
    ("spec_rows_beyond_flag_memory", {"spec.toml": _SPEC + "seeds = 100\n" + '[[sweep.grid]]\nkey = "gains.kappa_g"\n'
                                      f"values = {_values(100, 1e-2)}\n" + '[[sweep.grid]]\nkey = "gains.kappa_f"\n'
                                      f"values = {_values(100, 1e-2)}\n"}, SWEEP + ["--memory", "64MiB", "--out", "{out}"],
     "sweep.seeds"),
    # jaxtvfc run's sanity rules on every variant
    ("spec_variant_window_outside_run", {"spec.toml": _SPEC + '[[sweep.grid]]\nkey = "metrics.window"\n'
                                         'values = [[0.2, 1.0], [5.0, 9.0]]\n'}, SWEEP + ["--out", "{out}"], "sweep.grid[0]"),
    ("spec_variant_attack_after_run", {"spec.toml": _SPEC + '[[sweep.grid]]\nkey = "scenario.duration"\nvalues = [1.0, 0.25]\n'
                                       '[sweep.set]\n"metrics.window" = [0.1, 0.25]\n'}, SWEEP + ["--dry-run"], "sweep.grid[0]"),
    # overrides and flags
    ("sweep_override_comma_list", {"spec.toml": _SPEC + _GRID}, SWEEP + ["gains.kappa_f=1,2", "--out", "{out}"],
     "gains.kappa_f"),
    ("sweep_override_unknown_section", {"spec.toml": _SPEC + _GRID}, SWEEP + ["swep.seeds=2", "--out", "{out}"],
     "swep.seeds"),
    ("sweep_override_spec_key", {"spec.toml": _SPEC + _GRID}, SWEEP + ["sweep.seedz=2", "--out", "{out}"],
     "sweep.seedz"),
    ("sweep_memory_text", {"spec.toml": _SPEC + _GRID}, SWEEP + ["--memory", "lots", "--out", "{out}"], "--memory"),
    ("sweep_memory_too_small", {"spec.toml": _SPEC + _GRID}, SWEEP + ["--memory", "2MiB", "--out", "{out}"], "--memory"),
    ("sweep_chunk_size_zero", {"spec.toml": _SPEC + _GRID}, SWEEP + ["--chunk-size", "0", "--out", "{out}"],
     "--chunk-size"),
    ("sweep_devices_too_many", {"spec.toml": _SPEC + _GRID}, SWEEP + ["--devices", "999", "--out", "{out}"], "--devices"),
    ("sweep_out_is_file", {"spec.toml": _SPEC + _GRID}, SWEEP + ["--out", "{d}/afile"], "--out"),
    # resuming an interrupted run directory under other settings
    ("resume_another_spec", {"spec.toml": _SPEC + _GRID, "prev/manifest.json": _manifest(spec_hash="0123456789abcdef")},
     SWEEP + ["--out", "{d}/prev"], "--out"),
    ("resume_another_precision", {"spec.toml": _SPEC + _GRID, "prev/manifest.json": _manifest(precision="float32")},
     SWEEP + ["--out", "{d}/prev"], "--out"),
    ("resume_another_chunk_size", {"spec.toml": _SPEC + _GRID, "prev/manifest.json": _manifest()},
     SWEEP + ["--chunk-size", "4", "--out", "{d}/prev"], "--chunk-size"),
    ("resume_torn_manifest", {"spec.toml": _SPEC + _GRID, "prev/manifest.json": '{"format": 1, "spec_'},
     SWEEP + ["--out", "{d}/prev"], "manifest.json"),
    # jaxtvfc sensitivity
    ("sens_objective_unknown", {}, SENS + ["--wrt", "gains.kappa_g", "--objective", "restoration"], "--objective"),
    ("sens_wrt_unknown_key", {}, SENS + ["--wrt", "gains.kapa_g"], "gains.kapa_g"),
    ("sens_wrt_empty", {}, SENS + ["--wrt", ","], "--wrt"),
    ("sens_seeds_zero", {}, SENS + ["--wrt", "gains.kappa_g", "--seeds", "0"], "--seeds"),
    ("sens_plot_suffix", {}, SENS + ["--wrt", "gains.kappa_g", "--plot", "{d}/fig.jpg"], "--plot"),
    ("sens_scenario_form_out", {}, SENS + ["--wrt", "gains.kappa_g", "--out", "{out}"], "--out"),
    ("sens_sweep_form_json", {"spec.toml": _SPEC + _GRID},
     ["sensitivity", "{d}/spec.toml", "--wrt", "gains.kappa_g", "--json", "{d}/r.json"], "--json"),
    # jaxtvfc sobol
    ("sobol_reversed_bounds", {}, SOBOL + ["--vary", "gains.kappa_g=1.2:0.4"], "--vary"),
    ("sobol_equal_bounds", {}, SOBOL + ["--vary", "gains.kappa_g=1:1"], "--vary"),
    ("sobol_no_range", {}, SOBOL + ["--vary", "gains.kappa_g=1.2"], "--vary"),
    ("sobol_text_bounds", {}, SOBOL + ["--vary", "gains.kappa_g=low:high"], "--vary"),
    ("sobol_unknown_key", {}, SOBOL + ["--vary", "gains.kapa_g=0.4:1.2"], "--vary"),
    ("sobol_vector_key", {}, SOBOL + ["--vary", "attack[0].bias=0:1"], "--vary"),
    ("sobol_key_twice", {}, SOBOL + ["--vary", "gains.kappa_g=0.4:1", "--vary", "gains.kappa_g=1:2"], "--vary"),
    ("sobol_n_zero", {}, SOBOL + ["--vary", "gains.kappa_g=0.4:1.2", "--n", "0"], "--n"),
    ("sobol_objective_unknown", {}, SOBOL + ["--vary", "gains.kappa_g=0.4:1.2", "--objective", "x"], "--objective"),
    # jaxtvfc attack-search
    ("search_agent_zero", {}, SEARCH + ["--agent", "0", "--budget", "1"], "--agent"),
    ("search_agent_beyond", {}, SEARCH + ["--agent", "7", "--budget", "1"], "--agent"),
    ("search_budget_negative", {}, SEARCH + ["--agent", "1", "--budget", "-1"], "--budget"),
    ("search_budget_nan", {}, SEARCH + ["--agent", "1", "--budget", "nan"], "--budget"),
    ("search_stealth_above_one", {}, SEARCH + ["--agent", "1", "--budget", "1", "--stealth", "2"], "--stealth"),
    ("search_knots_zero", {}, SEARCH + ["--agent", "1", "--budget", "1", "--knots", "0"], "--knots"),
    ("search_chi_table_text", {}, SEARCH + ["--agent", "1", "--budget", "1", "--chi-table", "20,lots"], "--chi-table"),
    ("search_t_start_after_run", {}, SEARCH + ["--agent", "1", "--budget", "1", "--t-start", "5.0"], "--t-start"),
]

CASE_IDS = [c[0] for c in FILE_CASES] + [c[0] for c in OUT_CASES] + [c[0] for c in SWEEP_CASES]

# One interpreter runs every case through the real entry point; each result records the exit code,
# stdout, stderr, the wall time, the growth of the process's peak resident memory (bytes) and any
# exception that escaped main().
_HARNESS = """
import contextlib, io, json, resource, sys, time, traceback
from jaxtvfc.cli import main
cases = json.loads(open(sys.argv[1]).read())
out = {}
for case in cases:
    stdout, stderr = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    escaped = ""
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        try:
            code = main(case["argv"])
        except SystemExit as exc:
            code = exc.code
        except BaseException:
            code, escaped = None, traceback.format_exc()
    out[case["id"]] = dict(code=code, stdout=stdout.getvalue(), stderr=stderr.getvalue(),
                           wall=time.perf_counter() - t0, escaped=escaped,
                           peak_growth=(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) * 1024)
print(json.dumps(out))
"""


def _case_argv(case_id: str, d: Path) -> tuple[list, Path]:
    out = d / "out"
    for cid, text, extra, _ in FILE_CASES:
        if cid == case_id:
            return ["run", str(d / "scenario.toml"), *extra, "--out", str(out)], out
    for cid, argv, _ in OUT_CASES:
        if cid == case_id:
            return [a.format(d=d, out=out) for a in argv], out
    for cid, _, argv, _ in SWEEP_CASES:
        if cid == case_id:
            return [a.format(d=d, out=out) for a in argv], out
    raise KeyError(case_id)


@pytest.fixture(scope="module")
def malformed(tmp_path_factory):
    """Every case in one interpreter: ``{id: result}`` plus each case's directory."""
    root = tmp_path_factory.mktemp("malformed")
    cases, dirs = [], {}
    for cid in CASE_IDS:
        d = root / cid
        d.mkdir()
        (d / "afile").write_text("not a directory\n")
        (d / "fullrun").mkdir()
        (d / "fullrun" / "run_info.json").write_text(json.dumps({"quick": False}))
        (d / "fullbench").mkdir()
        (d / "fullbench" / "bench.json").write_text(json.dumps({"preset": "full"}))
        text = next((c[1] for c in FILE_CASES if c[0] == cid), _SC if cid in SWEEP_IDS else "")
        if isinstance(text, bytes):
            (d / "scenario.toml").write_bytes(text)
        elif text is not None:
            (d / "scenario.toml").write_text(text)
        for name, body in next((c[1] for c in SWEEP_CASES if c[0] == cid), {}).items():
            (d / name).parent.mkdir(parents=True, exist_ok=True)
            if "{hash}" in body:
                from jaxtvfc.sweep.spec import load_spec

                body = body.replace("{hash}", load_spec(d / "spec.toml").digest())
            (d / name).write_text(body)
        argv, out = _case_argv(cid, d)
        cases.append(dict(id=cid, argv=argv))
        dirs[cid] = (d, out)
    spec = root / "cases.json"
    spec.write_text(json.dumps(cases))
    proc = subprocess.run([sys.executable, "-c", _HARNESS, str(spec)], capture_output=True, text=True,
                          timeout=600, cwd=REPO, env=ENV)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1]), dirs


SWEEP_IDS = {c[0] for c in SWEEP_CASES}


def test_the_table_has_at_least_60_cases():
    assert len(CASE_IDS) == len(set(CASE_IDS)) >= 60
    assert len(SWEEP_CASES) >= 40  # issue 20: sweep / sensitivity / sobol / attack-search cases


@pytest.mark.parametrize("case_id", CASE_IDS)
def test_malformed_input_is_refused(malformed, case_id):
    results, dirs = malformed
    r = results[case_id]
    field = next(c[-1] for c in FILE_CASES + OUT_CASES + SWEEP_CASES if c[0] == case_id)
    assert not r["escaped"], r["escaped"]
    assert "Traceback" not in r["stderr"] + r["stdout"], r["stderr"]
    assert r["code"] == 2, (r["code"], r["stderr"][-2000:])
    errors = [line for line in r["stderr"].splitlines() if line.startswith("ERROR: ")]
    assert len(errors) == 1, r["stderr"]
    named = field in errors[0] if field.endswith((".toml", ".json")) else errors[0].startswith(f"ERROR: {field}")
    assert named, (field, errors[0])
    _, out = dirs[case_id]
    if out.is_dir():
        assert list(out.iterdir()) == [], list(out.iterdir())


def test_resource_errors_say_what_would_allow_the_run(malformed):
    results, _ = malformed
    steps = results["duration_1e9"]["stderr"]
    assert "10,000,000" in steps and "scenario.dt" in steps
    mem = results["memory_bomb_recording"]["stderr"]
    assert "needs about" in mem and "scenario.record_every >=" in mem and "--memory" in mem
    budget = results["memory_budget_recording"]["stderr"]
    assert "--memory 600 MiB" in budget, budget
    seeds = results["paper_seeds_bomb"]["stderr"]
    assert "--seeds" in seeds and "or fewer" in seeds, seeds
    # Sweeps too big for the machine or for --memory: refused from the counts, before any variant,
    # index or table is built (10^4 x 10^3 values x 100 seeds would be 10^9 rows).
    for cid in ("spec_issue_grid_1e4_x_1e3_x_100", "spec_rows_beyond_memory", "spec_rows_beyond_flag_memory"):
        err = results[cid]["stderr"]
        assert "runs fit" in err or "points is more than" in err, (cid, err)
        assert results[cid]["peak_growth"] < 2**30, (cid, results[cid]["peak_growth"])


def test_warnings_for_valid_but_partial_windows(tmp_path):
    """A metrics window reaching past the end is run, with a warning that says what it covers."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxtvfc
    from jaxtvfc import limits

    sc = jaxtvfc.make_scenario(scenario=dict(duration=20.0, mode="cl_gain"), metrics=dict(window=[15.0, 40.0]),
                               tuning=dict(t_tune=30.0))
    warnings = limits.sanity(sc.config, sc.params, record_every=10)
    assert any("metrics.window" in w and "[15, 20]" in w for w in warnings), warnings
    assert any("tuning.t_tune" in w for w in warnings), warnings
    assert limits.sanity(sc.config, sc.params, record_every=400) != []  # 5 records: coarse


def test_caps_apply_to_the_python_api_too():
    import jaxtvfc
    from jaxtvfc import limits

    with pytest.raises(limits.ResourceError) as err:
        jaxtvfc.make_scenario(scenario=dict(duration=1e9))
    assert err.value.field == "scenario.duration"
    assert issubclass(limits.ResourceError, jaxtvfc.ScenarioError)


def test_parse_size():
    from jaxtvfc.resources import ResourceError, format_size, parse_size

    assert parse_size("4GiB") == 4 * 2**30
    assert parse_size("512MiB") == 512 * 2**20
    assert parse_size("2G") == 2 * 10**9
    assert parse_size(" 1.5 gb ") == 1.5e9
    assert parse_size("1.5gib") == int(1.5 * 2**30)
    assert parse_size("1e9") == 10**9
    assert parse_size("2000000") == 2_000_000
    for bad in ("", "x", "4 GiBs", "-1G", "0", "1e999G", "4 parsecs"):
        with pytest.raises(ResourceError) as info:
            parse_size(bad)
        assert info.value.field == "--memory"
    assert format_size(3 * 2**30) == "3 GiB"


def test_machine_memory_is_capped_by_a_cgroup_limit(tmp_path):
    from jaxtvfc.resources import machine_memory

    proc = tmp_path / "proc"
    proc.mkdir()
    (proc / "meminfo").write_text("MemTotal: 16000000 kB\nMemAvailable: 8000000 kB\n")
    v2 = tmp_path / "v2"
    v2.mkdir()
    assert machine_memory(proc, v2) == 8000000 * 1024  # no limit file: MemAvailable
    (v2 / "memory.max").write_text("max\n")
    assert machine_memory(proc, v2) == 8000000 * 1024  # unlimited
    (v2 / "memory.max").write_text(f"{2 * 2**30}\n")
    (v2 / "memory.current").write_text(f"{2**29}\n")
    assert machine_memory(proc, v2) == 2 * 2**30 - 2**29
    v1 = tmp_path / "v1"
    (v1 / "memory").mkdir(parents=True)
    (v1 / "memory" / "memory.limit_in_bytes").write_text(f"{2**30}\n")
    (v1 / "memory" / "memory.usage_in_bytes").write_text("0\n")
    assert machine_memory(proc, v1) == 2**30


# ----------------------------------------------------------------------------------------------
# jaxtvfc run: Ctrl-C
# ----------------------------------------------------------------------------------------------


@pytest.mark.slow  # a real process under Ctrl-C
def test_sigint_during_run_exits_130_with_one_line(tmp_path):
    path = tmp_path / "long.toml"
    path.write_text("[scenario]\nduration = 50000.0\nrecord_every = 0\n[metrics]\nwindow = [15.0, 40.0]\n")
    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, "-m", "jaxtvfc", "run", str(path), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=ENV,
                            preexec_fn=default_sigint)
    deadline = time.time() + 120
    while not out.is_dir() and time.time() < deadline:  # the directory appears once every check passed
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)  # a hang guard (a run of 50,000 s would not end)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "interrupted" in stderr, stderr
    assert len([line for line in stderr.splitlines() if line.strip()]) == 1, stderr
    assert not (out / "run_info.json").exists() and not (out / "metrics.json").exists()


# ----------------------------------------------------------------------------------------------
# jaxtvfc paper: interrupted twice, resumed, byte-identical to an uninterrupted run
# ----------------------------------------------------------------------------------------------

TIMINGS = {"run_info.json"}  # the only output that holds timings (and versions, git revision)


@pytest.fixture(scope="session")
def paper_cache(tmp_path_factory):
    """A compile cache shared by this session's paper runs (keyed by this CPU; cold at start)."""
    return tmp_path_factory.mktemp("xla_cache")


def _paper(out, cache, **kw):
    env = dict(ENV, JAXTVFC_XLA_CACHE=str(cache))
    return subprocess.Popen([sys.executable, "-m", "jaxtvfc", "paper", "--quick", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=env,
                            preexec_fn=default_sigint, **kw)


@pytest.fixture(scope="session")
def paper_reference(tmp_path_factory, paper_cache):
    """One uninterrupted ``jaxtvfc paper --quick`` (about 1 min), shared by the paper tests of this
    file (also the outputs' no-timings check: one paper run fewer than the in-process fixture
    would cost): ``(out directory, wall seconds measured around the subprocess)``."""
    out = tmp_path_factory.mktemp("paper_ref")
    t0 = time.perf_counter()
    proc = _paper(out, paper_cache)
    stdout, stderr = proc.communicate(timeout=1200)
    wall = time.perf_counter() - t0
    assert proc.returncode == 0, stderr[-3000:]
    return out, wall


def _parts(out: Path) -> list:
    """The finished groups: the session items of paper's resume state (jaxtvfc.sweep.session)."""
    chunks = out / ".partial" / "chunks"
    return sorted(chunks.glob("chunk-*.npz")) if chunks.is_dir() else []


def _wait_for_parts(proc, out: Path, n: int, timeout: float = 900) -> None:
    deadline = time.time() + timeout
    while len(_parts(out)) < n:
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.time() < deadline, "no group finished in time"
        time.sleep(0.1)


def _outputs(out: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file() and p.name not in TIMINGS}


@pytest.mark.slow
def test_paper_interrupted_killed_and_resumed_equals_uninterrupted(tmp_path, paper_reference, paper_cache):
    reference, _ = paper_reference
    out = tmp_path / "paper"
    # 1. SIGINT once the first group is stored: one line, exit 130, nothing marked complete.
    proc = _paper(out, paper_cache)
    _wait_for_parts(proc, out, 1)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)  # a hang guard: not held up until the running group ends
    assert proc.returncode == 130, stderr[-3000:]
    assert "Traceback" not in stderr and "interrupted" in stderr and "resume" in stderr, stderr
    assert not (out / "run_info.json").exists()
    n_done = len(_parts(out))
    assert n_done >= 1
    sessions = json.loads((out / ".partial" / "manifest.json").read_text())["sessions"]
    assert [s["status"] for s in sessions] == ["interrupted"], sessions  # the sweeps' interrupt rule
    # 2. Rerun; SIGKILL once a further group is stored: nothing that looks complete is left.
    proc = _paper(out, paper_cache)
    _wait_for_parts(proc, out, n_done + 1)
    proc.send_signal(signal.SIGKILL)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "run_info.json").exists()
    n_done = len(_parts(out))
    sessions = json.loads((out / ".partial" / "manifest.json").read_text())["sessions"]
    assert [s["status"] for s in sessions] == ["interrupted", "running"], sessions  # killed: never closed
    # 3. Resume to the end: the stored groups are not recomputed, and every file equals the reference.
    proc = _paper(out, paper_cache)
    stdout, stderr = proc.communicate(timeout=1200)
    assert proc.returncode == 0, stderr[-3000:]
    assert f"resuming: {n_done} of 7 groups already done" in stdout, stdout
    assert (out / "run_info.json").is_file() and not (out / ".partial").exists()
    info = json.loads((out / "run_info.json").read_text())
    assert sum(g["resumed"] for g in info["groups"]) == n_done
    ref, got = _outputs(reference), _outputs(out)
    assert sorted(got) == sorted(ref)
    assert {p for p in got if p.endswith((".png", ".pdf"))}, got.keys()
    differ = [name for name in ref if ref[name] != got[name]]
    assert differ == [], differ  # tables, report, PNG and PDF: byte-identical
    assert not any(p.name.endswith(".tmp") for p in out.iterdir())


@pytest.mark.slow  # the reference paper --quick run above (about a minute)
def test_paper_outputs_hold_no_timings_or_dates(paper_reference):
    import jax

    out, wall_s = paper_reference
    report = (out / "REPORT.md").read_text()
    assert not re.search(r"wall time \d|wall \[s\]|load average|\d+(\.\d+)? s wall", report)
    for pdf in out.glob("*.pdf"):
        data = pdf.read_bytes()
        assert b"/CreationDate" not in data and b"/ModDate" not in data, pdf.name
    for png in out.glob("*.png"):
        assert b"Software" not in png.read_bytes()[:4096], png.name
    info = json.loads((out / "run_info.json").read_text())
    assert info["quick"] is True and info["seeds"] == 2 and info["command"] == "paper"
    assert info["wall_s"] >= info["simulate_s"] + info["outputs_s"] - 0.15  # the whole, rounded to 0.1 s
    assert info["wall_s"] <= wall_s + 0.05  # within the time the fixture measured around the subprocess
    assert info["versions"]["jaxlib"] == jax.__version__ and set(info["git"]) == {"commit", "dirty"}


@pytest.mark.slow
def test_paper_uses_the_compile_cache_it_is_given(paper_reference, paper_cache):
    """The compile cache the run was given is in use, under a CPU-keyed subdirectory."""
    out, _ = paper_reference
    info = json.loads((out / "run_info.json").read_text())
    used = Path(info["compilation_cache"])
    assert used.parent == paper_cache and any(used.iterdir())


def test_paper_quick_defaults_away_from_the_committed_results():
    from jaxtvfc.analysis import bench, paper

    assert paper.QUICK_OUT != paper.DEFAULT_OUT and paper.QUICK_OUT.startswith("results/quick/")
    assert bench.QUICK_OUT != bench.DEFAULT_OUT and bench.QUICK_OUT.startswith("results/quick/")
    ignored = subprocess.run(["git", "check-ignore", "-q", "results/quick/paper/table1.csv"], cwd=REPO)
    assert ignored.returncode in (0, 128)  # 128: not a git checkout (an sdist)
    if ignored.returncode == 0:
        assert subprocess.run(["git", "check-ignore", "-q", "results/paper/.partial/chunks/chunk-000000.npz"],
                              cwd=REPO).returncode == 0


@pytest.mark.slow
def test_sigkill_while_writing_the_outputs_leaves_no_torn_file(tmp_path, paper_cache):
    """Killed while the figures are written: every file present is whole; no run_info.json."""
    out = tmp_path / "paper"
    proc = _paper(out, paper_cache)
    deadline = time.time() + 1200
    while not (out.is_dir() and list(out.glob("*.png"))):
        assert proc.poll() is None and time.time() < deadline
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert not (out / "run_info.json").exists()
    for p in out.iterdir():
        if p.suffix == ".png":
            assert p.read_bytes().endswith(b"IEND\xaeB`\x82"), p.name
        if p.suffix == ".pdf":
            assert p.read_bytes().rstrip().endswith(b"%%EOF"), p.name


# ----------------------------------------------------------------------------------------------
# The compile cache
# ----------------------------------------------------------------------------------------------

_CACHE_SCRIPT = """
import sys
import jax, jax.numpy as jnp
from jaxtvfc import host as _xla_cache
_xla_cache.cpu_fingerprint = lambda cpuinfo=None: sys.argv[2]   # pretend to be another CPU
hits = []
jax.monitoring.register_event_listener(
    lambda name, **kw: hits.append(name) if name == "/jax/compilation_cache/cache_hits" else None)
where = _xla_cache.enable_compile_cache(sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
f = lambda x: jnp.tanh(x @ x.T).sum() + jnp.sin(x).mean()
jax.jit(f)(jnp.ones((64, 64))).block_until_ready()
written = len(hits)
jax.clear_caches()  # this process's compiled code gone: the next compile reads the persistent cache
jax.jit(f)(jnp.ones((64, 64))).block_until_ready()
print(where, written, len(hits))
"""


def test_compile_cache_is_keyed_by_the_cpu(tmp_path, monkeypatch):
    """A process under CPU key a writes the entry into the key's directory and reads it back; the
    directory of another CPU key is another one (JAX reads only the directory it is given)."""
    from jaxtvfc import host

    proc = subprocess.run([sys.executable, "-c", _CACHE_SCRIPT, str(tmp_path), "a" * 16], capture_output=True,
                          text=True, timeout=120, cwd=REPO, env=ENV)
    assert proc.returncode == 0, proc.stderr
    where, written, read = proc.stdout.split()
    assert int(written) == 0 and int(read) >= 1, proc.stdout  # cold, then read back
    dirs = {}
    for key in ("a" * 16, "b" * 16):
        monkeypatch.setattr(host, "cpu_fingerprint", lambda cpuinfo=None, key=key: key)
        dirs[key] = host.cache_dir(tmp_path)
    assert Path(where) == dirs["a" * 16] and dirs["a" * 16].parent == dirs["b" * 16].parent == tmp_path
    assert dirs["b" * 16] != dirs["a" * 16] and not dirs["b" * 16].exists()
    entries = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert entries and all(dirs["a" * 16] in p.parents for p in entries)  # what the process wrote: under key a


def test_cpu_fingerprint_and_default_off(monkeypatch):
    from jaxtvfc import host as _xla_cache

    base = "processor\t: 0\nvendor_id\t: X\nmodel name\t: CPU 1\nflags\t\t: sse avx avx2\n\nprocessor\t: 1\n"
    assert _xla_cache.cpu_fingerprint(base) == _xla_cache.cpu_fingerprint(base.replace("sse avx avx2", "avx2 sse avx"))
    assert _xla_cache.cpu_fingerprint(base) != _xla_cache.cpu_fingerprint(base.replace("avx2", "avx512f"))
    assert _xla_cache.cpu_fingerprint(base) != _xla_cache.cpu_fingerprint(base.replace("CPU 1", "CPU 2"))
    monkeypatch.delenv(_xla_cache.XLA_CACHE_ENV, raising=False)
    assert _xla_cache.enable_compile_cache() is None
    for off in ("0", "off", ""):
        assert _xla_cache.enable_compile_cache(off) is None
