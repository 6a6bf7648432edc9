"""One scenario run into an output directory (what ``jaxtvfc run SCENARIO.toml --out DIR`` does).

:func:`run_scenario` checks the run (sanity and memory, :func:`jaxtvfc.resources.check_run`),
compiles and runs :func:`jaxtvfc.simulate_one` once, and writes ``metrics.json``,
``timeseries.parquet`` (when steps are recorded), the index series in resmetric's input format
(``export_resmetric``: :func:`jaxtvfc.tables.resmetric_figure`, every step recorded), the
figures the caller draws (``draw``), and ``run_info.json`` last (the manifest of
:mod:`jaxtvfc.io`), so an interrupted directory never looks complete.

``metrics.json`` and the Python API write "did not happen" the same way, by one rule: the API's
fixed-shape :class:`~jaxtvfc.metrics.Summary` holds ``-1`` beside a false flag
(``detection_delay`` with ``detected``, ``diverged_time`` with ``diverged``); ``metrics.json``
holds ``null`` in exactly those places and where the significance gate made ``irm`` or
``recovery_rate`` NaN (a dip shallower than ``metrics.dip_min_depth``). Every other number is
finite in both.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple, Optional

from jaxtvfc.errors import ScenarioError

__all__ = ["RunOptions", "RunResult", "metrics_json", "run_scenario"]


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """Options of :func:`run_scenario` (the flags of ``jaxtvfc run``), checked on construction by the
    declarations of the file keys they stand for.

    Attributes:
        out: the output directory (created; checked writable before the run).
        seed: the noise seed (``None``: the file's ``scenario.seed``).
        record_every: trajectory decimation in steps (``None``: the file's; 0: summary only).
        memory: the memory budget in bytes (``None``: the memory available).
        float32: run the Params in float32.
        plot: call ``draw`` (the overview figure) when steps are recorded.
        export_resmetric: also write the resmetric figure JSON: a file name, ``""`` for
            ``OUT/resmetric.json``, ``None`` for none (records every step).
        quiet: no warnings printed.
        scenario_file, overrides: the scenario's file and its overrides, recorded in the manifest.

    Raises:
        ScenarioError: on the flag (``--seed``, ``--record-every``, ``--export-resmetric``).
    """

    out: str
    seed: Optional[int] = None
    record_every: Optional[int] = None
    memory: Optional[int] = None
    float32: bool = False
    plot: bool = True
    export_resmetric: Optional[str] = None
    quiet: bool = False
    scenario_file: str = ""
    overrides: tuple[str, ...] = ()

    def __post_init__(self):
        from jaxtvfc import limits
        from jaxtvfc.config import Config
        from jaxtvfc.params import check_plain
        from jaxtvfc.scenario import INPUT_KEYS

        if self.seed is not None:
            check_plain("--seed", INPUT_KEYS["scenario.seed"], self.seed)
            limits.check_seed("--seed", self.seed)
        if self.record_every is not None:
            check_plain("--record-every", Config.decls()["record_every"], self.record_every)
        ex = self.export_resmetric
        if ex is None:
            return
        if self.record_every not in (None, 1):
            raise ScenarioError("--export-resmetric", f"needs every step recorded: --record-every 1 or no "
                                f"--record-every (got --record-every {self.record_every})")
        if ex and not Path(ex).resolve().parent.is_dir():
            raise ScenarioError("--export-resmetric", f"the folder of {ex!r} does not exist")
        if ex and Path(ex).is_dir():
            raise ScenarioError("--export-resmetric", f"{ex!r} is a folder; give a file name "
                                "(e.g. resmetric.json) or no value (OUT/resmetric.json)")


class RunResult(NamedTuple):
    """What :func:`run_scenario` wrote.

    Attributes:
        metrics: ``metrics.json``'s content (the summary, "did not happen" as ``None``, and the
            run's scenario, seed, n_steps, record_every, mode, x64).
        out: the output directory.
        written: the files written (``run_info.json`` last, not listed).
        record_every: the decimation used.
        compile_s, simulate_s: seconds of the compile and of the run.
    """

    metrics: dict
    out: Path
    written: tuple[str, ...]
    record_every: int
    compile_s: float
    simulate_s: float


def metrics_json(summary) -> dict:
    """A :class:`~jaxtvfc.metrics.Summary` as JSON values, "did not happen" as ``null``.

    The API's ``-1`` beside a false flag becomes ``null`` (``detection_delay`` where not
    ``detected``, ``diverged_time`` where not ``diverged``); a non-finite value (none is produced
    by construction) would be ``null`` too, never a made-up number.
    """
    import numpy as np

    out = {}
    for k, v in summary._asdict().items():
        a = np.asarray(v)
        if a.dtype == bool:
            out[k] = a.tolist()
        else:
            a = a.astype(float)
            out[k] = np.where(np.isfinite(a), a, np.nan).tolist()
    flags = {"detection_delay": "detected", "diverged_time": "diverged"}
    for key, flag in flags.items():
        if isinstance(out[key], list):
            out[key] = [(d if f else None) for d, f in zip(out[key], out[flag])]
        else:
            out[key] = out[key] if out[flag] else None

    def clean(x):
        if isinstance(x, list):
            return [clean(y) for y in x]
        return None if isinstance(x, float) and not np.isfinite(x) else x

    return {k: clean(v) for k, v in out.items()}


def _attack_names(doc: Optional[dict]) -> dict:
    """Agent index -> its ``[[attack]]`` table as the file writes it (``"attack[0]"``)."""
    tables = (doc or {}).get("attack", [])
    tables = [tables] if isinstance(tables, dict) else tables
    names = {}
    for q, a in enumerate(tables if isinstance(tables, list) else []):
        if isinstance(a, dict) and isinstance(a.get("agent"), int):
            names[a["agent"] - 1] = f"attack[{q}]"
    return names


def _resolved(sc) -> dict:
    """The resolved scenario (every Config field and Params leaf) as JSON values."""
    import enum

    import numpy as np

    def plain(v):
        if isinstance(v, enum.Enum):
            return v.value
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        return v

    def number(x):  # JSON has no inf: written as TOML spells it, "inf"
        if isinstance(x, list):
            return [number(y) for y in x]
        return x if np.isfinite(x) else str(x)

    config = {f.name: plain(getattr(sc.config, f.name)) for f in dataclasses.fields(sc.config)}
    params = {k: number(np.asarray(v, dtype=float).tolist()) for k, v in sc.params._asdict().items()}
    return dict(name=sc.name, description=sc.description, config=config, params=params)


def _simulate(name: str, cfg, params, seed: int, every: int, progress) -> tuple[Any, float, float]:
    """Compile and run :func:`jaxtvfc.simulate_one` once: ``(result on the host, compile s, run s)``."""
    import functools

    import jax
    import jax.random as jr

    from jaxtvfc import simulate_one

    t0 = time.perf_counter()
    step = jax.jit(functools.partial(simulate_one, cfg, record_every=every))
    compiled = step.lower(params, jr.key(seed)).compile()
    t1 = time.perf_counter()
    if progress is not None:
        progress.update(1, desc=f"{name}: simulating {cfg.n_steps:,} steps")
    res = jax.device_get(compiled(params, jr.key(seed)))
    if progress is not None:
        progress.update(1)
    return res, t1 - t0, time.perf_counter() - t1


def _write_outputs(out: Path, sc, res, m: dict, every: int, opts: RunOptions, draw) -> list[str]:
    """``metrics.json``, the resmetric figure, ``timeseries.parquet`` and the drawn figures."""
    from jaxtvfc import io, tables

    io.atomic_write_json(out / "metrics.json", m)
    written = ["metrics.json"]
    if opts.export_resmetric is not None:
        path = Path(opts.export_resmetric) if opts.export_resmetric else out / "resmetric.json"
        fig = tables.resmetric_figure(res.summary, res.trajectory, sc.config.dt,
                                      index_threshold=float(sc.params.index_threshold), name=sc.name, path=str(path))
        io.atomic_write_json(path, fig)
        written.append(str(path) if opts.export_resmetric else "resmetric.json")
    if every > 0:
        with io.atomic_path(out / "timeseries.parquet") as tmp:
            tables.timeseries_frame(res.trajectory).to_parquet(tmp, index=False)
        written.append("timeseries.parquet")
        if opts.plot and draw is not None:
            written += list(draw(sc, res, out))
    return written


def _metrics(sc, res, every: int, opts: RunOptions) -> dict:
    import jax

    m = metrics_json(res.summary)
    m.update(scenario=sc.name, seed=_seed(sc, opts), n_steps=sc.config.n_steps, record_every=every,
             mode=sc.config.mode.value, x64=bool(jax.config.read("jax_enable_x64")))
    return m


def _seed(sc, opts: RunOptions) -> int:
    from jaxtvfc import limits

    return limits.check_seed("scenario.seed", sc.seed) if opts.seed is None else opts.seed


def run_scenario(sc, opts: RunOptions, *, doc: Optional[dict] = None,
                 draw: Optional[Callable[[Any, Any, Path], Sequence[str]]] = None,
                 progress=None, warn: Optional[Callable[[list], None]] = None) -> RunResult:
    """Check, compile, run and write one scenario (module docstring).

    Args:
        sc: the scenario (:func:`jaxtvfc.scenario.build_scenario`).
        opts: the run's options.
        doc: the scenario's document (its ``[[attack]]`` tables name the warnings' agents).
        draw: ``(sc, result, out) -> file names``: the figures of a recorded run (the CLI's
            overview), drawn before the manifest is written.
        progress: an :class:`jaxtvfc.io.Progress` of two stages (compile, run), or ``None``.
        warn: receives the sanity and memory warnings (unless ``opts.quiet``).

    Raises:
        ScenarioError: a refused run (sizes, memory, an unusable ``out``), naming the setting.
    """
    import jax.numpy as jnp
    import jax.tree_util as jtu

    from jaxtvfc import io, resources
    from jaxtvfc.defaults import validate

    started = io.now()
    io.check_out_dir(opts.out, field="--out", create=False)
    if opts.float32:
        sc = sc._replace(params=jtu.tree_map(lambda x: jnp.asarray(x, jnp.float32), sc.params))
    cfg, params = sc.config, sc.params
    every, every_field = (opts.record_every, "--record-every") if opts.record_every is not None else \
        (cfg.record_every, "scenario.record_every")
    if opts.export_resmetric is not None:
        every, every_field = 1, "--export-resmetric"
    seed = _seed(sc, opts)
    estimate, warnings = resources.check_run(cfg, params, record_every=every, record_field=every_field,
                                             memory=opts.memory, attack_names=_attack_names(doc), timeseries=True)
    if warn is not None and not opts.quiet:
        warn(warnings)
    out = io.check_out_dir(opts.out, field="--out", create=True)
    io.begin_outputs(out)
    for stale in ("timeseries.parquet",) * (every == 0) + ("overview.png",) * (every == 0 or not opts.plot):
        (out / stale).unlink(missing_ok=True)  # a previous run's file this run will not rewrite
    validate(cfg, params)
    res, compile_s, sim_s = _simulate(sc.name, cfg, params, seed, every, progress)
    m = _metrics(sc, res, every, opts)
    written = _write_outputs(out, sc, res, m, every, opts, draw)
    info = io.new_manifest(
        "run", started=started, scenario_file=str(Path(opts.scenario_file).resolve()) if opts.scenario_file else "",
        overrides=list(opts.overrides), scenario=_resolved(sc), seed=seed, record_every=every, outputs=written,
        memory_estimate_bytes=estimate.total, peak_rss_bytes=resources.peak_rss(), compile_s=round(compile_s, 3),
        simulate_s=round(sim_s, 3),
    )
    io.write_manifest(out / io.MANIFEST, io.finish_manifest(info))  # last: the directory is complete
    return RunResult(m, out, tuple(written), every, compile_s, sim_s)
