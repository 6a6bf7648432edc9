"""What every command of :mod:`jaxtvfc.cli` shares (STYLE G35): one home for each set-up rule.

* **Precision.** :func:`add_precision` adds ``--float32``; :func:`enable_precision` enables float64
  unless it is given, before jaxtvfc builds an array (STYLE D17). A command without the flag runs
  in float64.
* **Loading with overrides.** :func:`load_scenario_doc` / :func:`load_scenario` read a scenario
  file and apply dotted ``KEY=VALUE`` overrides (STYLE G39), checked like the file;
  :func:`load_spec` does the same for a sweep spec (a scenario key joins ``sweep.set``;
  ``sweep.seeds``, ``sweep.seed``, ``sweep.noise``, ``sweep.name`` and ``sweep.metrics`` set the
  spec's own keys).
* **Ranges.** :func:`parse_ranges`: the one ``KEY=LO:HI`` grammar of every range flag
  (``gsa``/``sobol --vary``, ``attack-search --numbers``, ``calibrate --free`` with ``:log``).
* **Sizes and outputs.** :func:`memory_flag` reads ``--memory`` (:func:`jaxtvfc.resources.parse_size`);
  :func:`out_dir` checks an output directory before any work (:func:`jaxtvfc.io.check_out_dir`).
* **Errors.** :func:`report_error`: a :class:`~jaxtvfc.errors.JaxtvfcError` is one line
  ``ERROR: <field>: <what is allowed>`` on stderr and exit code :data:`EXIT_USAGE` (2), never a
  traceback; :func:`warn` prints ``WARNING: ...`` lines.
* **Progress.** :class:`Progress` (:class:`jaxtvfc.io.Progress`: a tqdm bar on a terminal, one
  line per update elsewhere) and :func:`run_in_worker`, which runs the work in a worker thread so
  that Ctrl-C reaches the main thread at once, even while XLA runs a long program.
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import threading
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, NamedTuple, Optional

from jaxtvfc.io import Progress

__all__ = [
    "EXIT_USAGE",
    "Progress",
    "add_precision",
    "enable_precision",
    "integer",
    "load_scenario",
    "load_scenario_doc",
    "load_spec",
    "memory_flag",
    "out_dir",
    "Range",
    "overrides_help",
    "parse_ranges",
    "report_error",
    "run_in_worker",
    "warn",
]

EXIT_USAGE = 2
"""Exit code of a refused input (a :class:`~jaxtvfc.errors.JaxtvfcError` or a usage error)."""

SPEC_KEYS = ("seeds", "seed", "noise", "name", "metrics")
"""The spec's own keys an override ``sweep.KEY=VALUE`` may set (axes are edited in the file)."""


# --- flags ---------------------------------------------------------------------------------------------


def integer(text: str) -> int:
    """An integer flag (its bounds are checked by the declaration of the key it stands for)."""
    try:
        return int(text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None


def add_precision(p: argparse.ArgumentParser) -> None:
    """Add ``--float32`` (default float64)."""
    p.add_argument("--float32", action="store_true", help="single precision (default float64)")


def enable_precision(args: Any) -> None:
    """float64 unless ``args.float32`` (commands without the flag: float64), before any array exists."""
    import jax

    jax.config.update("jax_enable_x64", not getattr(args, "float32", False))


def overrides_help(extra: str = "") -> str:
    """The help text of the ``KEY=VALUE`` positional arguments."""
    return 'dotted overrides KEY=VALUE, e.g. gains.kappa_g=0.5 "attack[0].delta=3" (values are TOML)' + extra


def memory_flag(text: Optional[str], field: str = "--memory") -> Optional[int]:
    """``--memory`` in bytes (``None`` when not given).

    Raises:
        ResourceError: not a size (:func:`jaxtvfc.resources.parse_size`).
    """
    from jaxtvfc.resources import parse_size

    return None if text is None else parse_size(text, field)


def out_dir(path, field: str = "--out", create: bool = True) -> Path:
    """An output directory, checked (and created when ``create``) before any work.

    Raises:
        OutputError: on ``field`` (:func:`jaxtvfc.io.check_out_dir`).
    """
    from jaxtvfc.io import check_out_dir

    return check_out_dir(path, field=field, create=create)


class Range(NamedTuple):
    """One ``KEY=LO:HI`` item of a range flag (``log``: ``KEY=LO:HI:log``, where the flag allows it)."""

    key: str
    lo: float
    hi: float
    log: bool = False


def parse_ranges(items: Sequence[str], flag: str, allow_log: bool = False) -> list[Range]:
    """The one ``KEY=LO:HI`` grammar of the range flags (``gsa --vary``, ``attack-search --numbers``,
    ``calibrate --free``, which also takes ``KEY=LO:HI:log``): a scenario key, two finite numbers
    with ``LO < HI``, each key once, at least one item.

    Raises:
        ScenarioError: on ``flag``, saying what is wrong and the allowed form.
    """
    from jaxtvfc.errors import ScenarioError
    from jaxtvfc.sweep.spec import parse_key

    form = "KEY=LO:HI or KEY=LO:HI:log" if allow_log else "KEY=LO:HI"
    out: list[Range] = []
    for item in items or ():
        key, eq, rng = str(item).partition("=")
        key = key.strip()
        parts = rng.split(":")
        log = allow_log and len(parts) == 3 and parts[2].strip() == "log"
        if log:
            parts = parts[:2]
        if not eq or not key or len(parts) != 2:
            raise ScenarioError(flag, f"{item!r} is not {form} (e.g. attack[0].delta=1:3)")
        try:
            parse_key(key, flag)
        except ScenarioError as err:
            raise ScenarioError(flag, err.message) from None
        try:
            lo, hi = float(parts[0]), float(parts[1])
        except ValueError:
            raise ScenarioError(flag, f"{item!r}: LO and HI must be numbers ({form})") from None
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ScenarioError(flag, f"{item!r}: the bounds must be finite ({form})")
        if not lo < hi:
            raise ScenarioError(flag, f"{item!r}: needs LO < HI (a uniform range), got {lo:g} >= {hi:g}"
                                + (f"; did you mean {key}={hi:g}:{lo:g}?" if lo > hi else ""))
        if any(r.key == key for r in out):
            raise ScenarioError(flag, f"{key!r} is given twice")
        out.append(Range(key, lo, hi, log))
    if not out:
        raise ScenarioError(flag, f"give at least one {form}")
    return out


# --- loading with overrides ------------------------------------------------------------------------------


def load_scenario_doc(path, overrides: Sequence[str] = ()):
    """``(document, scenario)`` of a scenario file with dotted overrides applied (checked like the file).

    A scenario without ``scenario.name`` is named after its file.

    Raises:
        ScenarioError: the file or an override is invalid (an override's error names its key).
    """
    from jaxtvfc.scenario import build_scenario, load_plugins, read_toml
    from jaxtvfc.sweep.spec import parse_override, set_key

    p = Path(path)
    doc, _ = read_toml(p)
    if overrides and "plugins" in doc:  # a plug-in's own keys must be known before an override names one
        load_plugins(doc["plugins"])
    for text in overrides or ():
        key, value = parse_override(text)
        set_key(doc, key, value, key)
    sc = build_scenario(doc)
    return doc, (sc._replace(name=p.stem) if sc.name == "scenario" else sc)


def load_scenario(path, overrides: Sequence[str] = ()):
    """The scenario of :func:`load_scenario_doc`."""
    return load_scenario_doc(path, overrides)[1]


def _toml_value(raw: str):
    """A command-line value as TOML (``8``, ``[1, 2]``, ``"x"``), else the bare string."""
    from jaxtvfc.sweep.keys import parse_value

    return parse_value(raw)


def load_spec(path, overrides: Sequence[str] = ()):
    """Load a sweep spec with dotted overrides applied (see the module docstring).

    Raises:
        SweepError: the spec or an override is invalid.
    """
    import tomllib

    from jaxtvfc.errors import ScenarioError, SweepError, did_you_mean
    from jaxtvfc.scenario import load_plugins, resolve_plugin_paths
    import jaxtvfc.sweep.spec as specmod

    if not overrides:
        return specmod.load_spec(path)
    p = Path(path)
    try:
        text = p.read_text()
        doc = tomllib.loads(text)
    except OSError as err:
        raise SweepError(str(p), f"cannot read sweep spec ({err.strerror})") from None
    except tomllib.TOMLDecodeError as err:
        raise SweepError(str(p), f"TOML syntax error: {err}") from None
    doc = resolve_plugin_paths(doc, p.parent)
    if "plugins" in doc:  # a plug-in's own keys must be known before an override names one
        try:
            load_plugins(doc["plugins"])
        except ScenarioError as err:
            raise SweepError(err.field, err.message) from None
    sw = doc.setdefault("sweep", {})
    if not isinstance(sw, dict):
        raise SweepError("sweep", "required: a [sweep] table")
    for item in overrides:
        head = item.split("=", 1)[0].strip()
        if head.startswith("sweep."):
            name = head[len("sweep."):]
            if name not in SPEC_KEYS or "=" not in item:
                raise SweepError(head, f"an override of the spec sets one of sweep.{', sweep.'.join(SPEC_KEYS)} "
                                 f"(KEY=VALUE){did_you_mean(name, SPEC_KEYS, 'sweep.')}; axes are edited in the file")
            sw[name] = _toml_value(item.split("=", 1)[1])
            continue
        key, value = specmod.parse_override(item, extra_sections=("sweep",))
        sw.setdefault("set", {})
        if not isinstance(sw["set"], dict):
            raise SweepError("sweep.set", 'must be a table of "key" = value')
        sw["set"][key] = copy.deepcopy(value)
    return specmod.parse_spec(doc, p.parent, p.stem, text)


# --- messages ----------------------------------------------------------------------------------------------


def warn(lines: Iterable[str] | str) -> None:
    """``WARNING: <line>`` on stderr, one per line."""
    for line in [lines] if isinstance(lines, str) else lines:
        print(f"WARNING: {line}", file=sys.stderr)


def report_error(err: object) -> int:
    """The house convention for a refused input: ``ERROR: <err>`` on stderr; returns :data:`EXIT_USAGE`."""
    print(f"ERROR: {err}", file=sys.stderr)
    return EXIT_USAGE


# --- progress ------------------------------------------------------------------------------------------------


def run_in_worker(fn: Callable[[], Any], progress: Optional[Progress] = None, poll: float = 0.25) -> Any:
    """Run ``fn()`` in a worker thread; the main thread only waits (and redraws ``progress``).

    Waiting in ``join(poll)`` keeps the main thread interruptible: Ctrl-C and SIGTERM reach it at
    once, even while XLA runs a long compiled program in the worker (:func:`jaxtvfc.cli.main`
    then exits without joining it). ``fn``'s exception is raised here.
    """
    box: dict = {}

    def target():
        try:
            box["value"] = fn()
        except BaseException as err:  # noqa: BLE001 - handed to the main thread
            box["error"] = err

    worker = threading.Thread(target=target, name="jaxtvfc-worker", daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(poll)
        if progress is not None:
            progress.refresh()
    if "error" in box:
        raise box["error"]
    return box["value"]
