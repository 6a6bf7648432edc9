"""Calibration studies: a ``[calibrate]`` file (rows of scenarios with targets, free numbers with
bounds and sources, mechanisms, mode readings) run by :func:`run_study` into ``calibration.json``
and ``REPORT.md`` (``jaxtvfc calibrate STUDY.toml``; the fit itself is
:func:`jaxtvfc.sensitivity.calibrate.calibrate`); :func:`refine_slices` recomputes only the
tolerance slices of a finished study, :func:`calibrate_scenario` fits one scenario file.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from jaxtvfc.errors import ScenarioError
from jaxtvfc.sensitivity.calibrate import CalibrateOptions, Mechanism, Row, calibrate, make_free, tolerance_slice
from jaxtvfc.sensitivity.calibrate_report import report_markdown, study_report

__all__ = ["calibrate_scenario", "refine_slices", "run_study", "study_options"]


def _study_rows(path, doc: dict, mode: str) -> list[Row]:
    """The study's rows with the resilient ones set to the mode reading ``mode``."""
    from jaxtvfc.scenario import build_scenario, read_toml

    rows = []
    for r in doc["calibrate"].get("row", []):
        sdoc, _ = read_toml((path.parent / r["scenario"]).resolve())
        if r.get("resilient", False):
            sdoc["scenario"]["mode"] = mode
        sc = build_scenario(sdoc)
        rows.append(Row(r.get("name", sc.name), sc.config, sc.params, sdoc, dict(r["targets"])))
    if not rows:
        raise ScenarioError("calibrate.row", "a study needs at least one [[calibrate.row]]")
    return rows


_OPTION_KEYS = {f.name for f in dataclasses.fields(CalibrateOptions)}


def study_options(cal: dict, **overrides) -> CalibrateOptions:
    """The :class:`CalibrateOptions` of a ``[calibrate]`` table (its keys that name options), with
    ``overrides`` (not None) on top.

    Raises:
        ScenarioError: on a key of the table that is neither an option nor a study key.
    """
    study_keys = {"name", "modes", "row", "free", "mechanism"}
    bad = sorted(set(cal) - _OPTION_KEYS - study_keys)
    if bad:
        raise ScenarioError(f"calibrate.{bad[0]}", "unknown key; allowed: " + ", ".join(sorted(_OPTION_KEYS | study_keys)))
    kw = {k: v for k, v in cal.items() if k in _OPTION_KEYS}
    kw.update({k: v for k, v in overrides.items() if v is not None})
    return CalibrateOptions(**kw)


def refine_slices(path, doc: dict, opts: CalibrateOptions, out, log=print) -> str:
    """Recompute only the tolerance slice of every mode reading of ``out/calibration.json`` (at its
    calibrated point, with ``opts``' slice settings), write it back and re-render the report."""
    from jaxtvfc import io

    cal = doc["calibrate"]
    results = json.loads((Path(out) / "calibration.json").read_text())
    for mode in results:
        log(f"slice of mode reading {mode}")
        rows = _study_rows(path, doc, mode)
        free = [make_free(rows[0].doc, rows[0].params, f["key"], f["lo"], f["hi"], log=bool(f.get("log", False)),
                          fit=bool(f.get("fit", True))) for f in cal.get("free", [])]
        if opts.relax:
            rows = [r._replace(cfg=dataclasses.replace(r.cfg, relax=True)) for r in rows]
        results[mode]["tolerance"]["slice"] = tolerance_slice(rows, free, results[mode]["best"]["theta"], opts)
        results[mode]["options"].update(slice_key=opts.slice_key, slice_points=opts.slice_points,
                                        slice_lo=opts.slice_lo, slice_hi=opts.slice_hi)
    io.atomic_write_text(Path(out) / "calibration.json", json.dumps(results, indent=1) + "\n")
    return study_report(path, doc, out, results)


def run_study(path, doc: dict, opts: CalibrateOptions, out, log=print) -> str:
    """Run a ``[calibrate]`` study under each mode reading; write ``calibration.json`` and
    ``REPORT.md`` into ``out``; return the report's text."""
    from jaxtvfc import io

    cal = doc["calibrate"]
    modes = cal.get("modes", ["cl_gain"])
    frees = cal.get("free", [])
    mechs = [Mechanism(m["name"], tuple(m["keys"])) for m in cal.get("mechanism", [])]
    results = {}
    for mode in modes:
        t0 = time.perf_counter()
        log(f"mode reading {mode}")
        rows = _study_rows(path, doc, mode)
        free = [make_free(rows[0].doc, rows[0].params, f["key"], f["lo"], f["hi"], log=bool(f.get("log", False)),
                          fit=bool(f.get("fit", True))) for f in frees]
        results[mode] = calibrate(rows, free, opts, mechanisms=mechs, log=log)
        results[mode]["wall_s"] = round(time.perf_counter() - t0, 1)
    io.atomic_write_text(Path(out) / "calibration.json", json.dumps(results, indent=1) + "\n")
    return study_report(path, doc, out, results)


def calibrate_scenario(path, doc: dict, sc, targets: dict, free: list, opts: CalibrateOptions, out, log=print) -> str:
    """Fit one scenario's free numbers to ``targets`` (``jaxtvfc calibrate SCENARIO --target ... --free ...``);
    write ``calibration.json`` and ``calibration.md`` into ``out``; return the report's text.

    Args:
        path: the scenario file (the report's title).
        doc, sc: its document (with the overrides applied) and the scenario built from it.
        targets: objective name -> target value.
        free: ``(key, lo, hi, log)`` per free number.
        opts: the fit's options.
        out: the output folder (created).
        log: progress lines.
    """
    from jaxtvfc import io

    free_ = [make_free(doc, sc.params, k, lo, hi, log=lg) for k, lo, hi, lg in free]
    rep = calibrate([Row(sc.name, sc.config, sc.params, doc, dict(targets))], free_, opts, log=log)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    text = report_markdown(sc.name, rep)
    io.atomic_write_text(out / "calibration.json", json.dumps(rep, indent=1) + "\n")
    io.atomic_write_text(out / "calibration.md", f"# Calibration of `{path}`\n\n" + text)
    return text
