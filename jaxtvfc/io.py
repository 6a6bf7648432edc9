"""Files the commands write: atomically, deterministically, with provenance and a manifest.

The one home of the host-side file rules (nothing here touches an array or ``jax.config``):

* **Atomic.** Every output goes through :func:`atomic_path` (or :func:`atomic_open`,
  :func:`atomic_write_bytes` / :func:`atomic_write_text` / :func:`atomic_write_json` /
  :func:`save_figure`, which use it): the content is written to a hidden temporary file in the
  same directory (``.<name>.<random>.tmp``), fsynced, given ordinary permissions (``0o666`` less
  the umask), renamed over the target (``os.replace``, atomic on POSIX), and the directory entry
  fsynced. A reader sees either the old file or the complete new one, never a torn one; a killed
  process leaves at most a hidden ``.tmp`` file, which :func:`remove_stale_temps` clears on the
  next run. An exception (Ctrl-C included) removes the temporary file.
* **Deterministic.** :func:`save_figure` is the one figure saver: PNG without the ``Software``
  text chunk, PDF with fixed ``Creator``/``Producer`` and no creation/modification dates (SVG: no
  date and a fixed ``svg.hashsalt``), so the same figure gives the same bytes on every run.
* **Provenance once.** :func:`provenance` is what every manifest records about the run's
  software and machine: precision, package versions, git revision (:func:`git_revision`), host,
  and the time it was written.
* **One manifest concept.** A manifest is a JSON file whose core is :func:`new_manifest`
  (``format``, ``command``, ``started``, ``finished`` and :func:`provenance`); each command adds
  its own fields. One-shot commands (``run``, ``paper``, ``bench``) write :data:`MANIFEST`
  (``run_info.json``) last, after removing it first (:func:`begin_outputs`): a directory without
  it is incomplete. Resumable run directories (``sweep``, the sensitivity sweep) keep
  :data:`SWEEP_MANIFEST` (``manifest.json``) from the first chunk on and set ``finished`` when the
  table is written. Both are written by :func:`write_manifest` and read by :func:`read_manifest`.
* **Progress on stderr.** :class:`Progress` is the one progress report of every command: a
  ``tqdm`` bar on a terminal; anywhere else (``nohup``, batch jobs, pipes, a log file) one plain
  line per update with done / total, rate and ETA, so a log shows how far a run got. It lives
  here, beside the other host-side outputs, because the library's sweep driver reports through it.
* **Checked first.** :func:`check_out_dir` refuses an output path that is a file, lies under a
  file, or cannot be created or written, raising :class:`OutputError` (exit 2 in the CLI) before
  any simulation runs.
"""

from __future__ import annotations

import contextlib
import datetime
import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from importlib import resources as _importlib_resources
from pathlib import Path
from typing import IO, Any, Optional

from jaxtvfc.errors import JaxtvfcError

__all__ = [
    "MANIFEST",
    "MANIFEST_FORMAT",
    "SWEEP_MANIFEST",
    "OutputError",
    "Progress",
    "atomic_open",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "begin_outputs",
    "check_out_dir",
    "file_digest",
    "finish_manifest",
    "git_revision",
    "is_temporary",
    "new_manifest",
    "now",
    "precision",
    "provenance",
    "read_manifest",
    "remove_stale_temps",
    "save_figure",
    "scenario_file",
    "sweeps_dir",
    "write_manifest",
]

MANIFEST = "run_info.json"
"""Written last by the one-shot commands (run, paper, bench): its presence marks a complete directory."""

SWEEP_MANIFEST = "manifest.json"
"""The manifest of a resumable run directory (sweep, sensitivity sweep): ``finished`` set when complete."""

MANIFEST_FORMAT = 1
"""Version of the manifest core (:func:`new_manifest`)."""

_TMP_SUFFIX = ".tmp"

#: Fixed metadata per figure format (no dates, no version strings that change on upgrade).
_FIGURE_METADATA = {
    "png": {"Software": None},
    "pdf": {"Creator": "jaxtvfc", "Producer": "jaxtvfc", "CreationDate": None, "ModDate": None},
    "svg": {"Creator": "jaxtvfc", "Date": None},
}


class OutputError(JaxtvfcError):
    """An output location is unusable (exit 2 in the CLI, before any work).

    Args:
        field: the option that names it (``"--out"``).
        message: what is wrong and what would work.
    """

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


# --- atomic files ------------------------------------------------------------------------------------


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def is_temporary(path) -> bool:
    """Whether ``path`` is named like a temporary file of :func:`atomic_path` (``.<name>.<random>.tmp``)."""
    name = Path(path).name
    return name.startswith(".") and name.endswith(_TMP_SUFFIX)


@contextlib.contextmanager
def atomic_path(path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it to ``path``.

    Write the whole file to the yielded path (any writer: ``open``, pandas, pyarrow, matplotlib
    with an explicit ``format=``). The parent directory is created if needed. On leaving the
    block the file is fsynced, given ordinary permissions and renamed over ``path``, and the
    directory is fsynced; on any exception (``KeyboardInterrupt`` included) the temporary file is
    removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=_TMP_SUFFIX, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600; outputs are ordinary files
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_open(path, mode: str = "w", newline: Optional[str] = None) -> Iterator[IO[Any]]:
    """:func:`atomic_path` as an open file (``mode`` ``"w"``: UTF-8 text, ``"wb"``: bytes)."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode must be 'w' or 'wb', got {mode!r}")
    with atomic_path(path) as tmp:
        if mode == "wb":
            with open(tmp, "wb") as fh:
                yield fh
        else:
            with open(tmp, "w", encoding="utf-8", newline=newline) as fh:
                yield fh


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def _strict(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by ``None`` (JSON has no NaN or Infinity)."""
    if isinstance(obj, float):
        return obj if obj == obj and obj not in (float("inf"), float("-inf")) else None
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict(v) for v in obj]
    return obj


def atomic_write_json(path, obj: Any) -> None:
    """Write ``obj`` as indented, strict JSON atomically (a non-finite number becomes ``null``)."""
    atomic_write_text(path, json.dumps(_strict(obj), indent=2, allow_nan=False) + "\n")


def save_figure(fig, path, *, dpi: int, formats: Optional[Sequence[str]] = None) -> list[Path]:
    """Save a matplotlib figure atomically and deterministically; the one figure saver.

    Args:
        fig: the figure (not closed here).
        path: ``*.png``, ``*.pdf`` or ``*.svg``; with ``formats``, a stem (a figure suffix is
            dropped) that gets one file per format.
        dpi: resolution.
        formats: e.g. ``("png", "pdf")``; default: the format of ``path``'s suffix.

    Returns:
        The files written.

    Raises:
        ValueError: an unsupported format.
    """
    import matplotlib

    path = Path(path)
    if formats is None:
        targets = [path]
    else:
        stem = path.with_suffix("") if path.suffix.lstrip(".").lower() in _FIGURE_METADATA else path
        targets = [stem.with_name(f"{stem.name}.{fmt}") for fmt in formats]
    for target in targets:
        if target.suffix.lstrip(".").lower() not in _FIGURE_METADATA:
            raise ValueError(f"save_figure: unsupported format {target.suffix!r} ({target.name}); "
                             f"allowed: {', '.join(_FIGURE_METADATA)}")
    for target in targets:
        fmt = target.suffix.lstrip(".").lower()
        with matplotlib.rc_context({"svg.hashsalt": "jaxtvfc"}), atomic_path(target) as tmp:
            fig.savefig(tmp, format=fmt, dpi=dpi, metadata=_FIGURE_METADATA[fmt])
    return targets


def remove_stale_temps(directory) -> list[Path]:
    """Delete the hidden temporary files a killed run left in ``directory`` (not recursive)."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    stale = [p for p in directory.iterdir() if is_temporary(p) and p.is_file()]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_out_dir(out, field: str = "--out", create: bool = True) -> Path:
    """Check that ``out`` can hold a command's outputs; create it (empty) when ``create``.

    Refuses: an existing file, a path under a file, a place that cannot be created or written.
    Writability is probed by creating (and removing) a temporary file, so that permissions,
    read-only file systems and ``root`` are all judged by the operating system itself.

    Returns:
        The directory as a :class:`~pathlib.Path`.

    Raises:
        OutputError: on ``field``, saying what is wrong.
    """
    if str(out).strip() == "":  # Path("") would be the working directory
        raise OutputError(field, "must be a directory path, got an empty string")
    out = Path(out).expanduser()
    if out.exists() and not out.is_dir():
        raise OutputError(field, f"{out} exists and is not a directory; give a directory (new or existing)")
    anchor = _nearest_existing(out.absolute())
    if not anchor.is_dir():
        raise OutputError(field, f"{out} lies under {anchor}, which is a file, not a directory")
    if not create:
        return out
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-probe.", suffix=_TMP_SUFFIX, dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        reason = err.strerror or type(err).__name__
        raise OutputError(field, f"cannot create or write the directory {out} ({reason}); choose a writable place") from None
    return out


def begin_outputs(out) -> None:
    """Mark ``out`` incomplete before writing: drop its manifest and any stale temporary files."""
    out = Path(out)
    remove_stale_temps(out)
    (out / MANIFEST).unlink(missing_ok=True)


# --- progress ----------------------------------------------------------------------------------------


class _Discard:
    """A text stream that keeps nothing (what the non-terminal :class:`Progress` gives tqdm to draw on)."""

    def write(self, text: str) -> int:
        return len(text)

    def flush(self) -> None:
        pass


class Progress:
    """A progress report on ``stream`` (default ``sys.stderr``), built on ``tqdm``.

    On a terminal: a ``tqdm`` bar, redrawn in place. Otherwise: one line per :meth:`update` (and
    one at the start), ``desc: done/total unit (pct %), rate, elapsed, ETA``, with the average
    rate since the start, so that ``nohup``, a batch job or a pipe logs how far the run got.
    ``quiet``: nothing is written.

    Args:
        total: units of work (chunks, runs, stages).
        initial: units already done (a resumed run).
        desc: what is running (the sweep's name).
        unit: the unit's name (``"run"``).
        quiet: write nothing.
        stream: where to write (default ``sys.stderr`` at construction).
    """

    def __init__(self, total: int, *, initial: int = 0, desc: str = "", unit: str = "it", quiet: bool = False,
                 stream: Optional[IO[str]] = None):
        from tqdm import tqdm

        self.stream = sys.stderr if stream is None else stream
        self.quiet = quiet
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty is not None and isatty())
        self._last = None
        if self.tty:
            self.bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, unit_scale=True, file=self.stream,
                            smoothing=0.1, dynamic_ncols=True, disable=quiet)
        else:  # the bookkeeping of tqdm (rate, ETA), written as one line per update by :meth:`_line`
            # tqdm's bookkeeping (count, elapsed time), drawing into nothing: its own output is for terminals
            self.bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, file=_Discard(), smoothing=0,
                            mininterval=3600, disable=quiet)
            self._unit = unit
            self._line()

    def _line(self) -> None:
        if self.quiet or self.tty:
            return
        from tqdm import tqdm

        d = self.bar.format_dict
        n, total, elapsed = d["n"], d["total"], d["elapsed"]
        if self._last == n:
            return
        self._last = n
        done = n - self.bar.initial
        rate = done / elapsed if elapsed > 0 and done > 0 else None
        pct = f" ({100 * n / total:.0f} %)" if total else ""
        rate_s = f"{rate:.3g} {self._unit}/s" if rate else f"? {self._unit}/s"
        eta = tqdm.format_interval((total - n) / rate) if rate and total else "?"
        head = f"{d['prefix']}: " if d["prefix"] else ""
        self.stream.write(f"{head}{n:,}/{total:,} {self._unit}{pct}, {rate_s}, elapsed "
                          f"{tqdm.format_interval(elapsed)}, ETA {eta}\n")
        self.stream.flush()

    def update(self, n: int = 1, desc: Optional[str] = None) -> None:
        """``n`` more units done (``desc``: a new description, e.g. the next stage)."""
        if desc is not None:
            self.bar.set_description_str(desc, refresh=False)
        self.bar.update(n)
        self._line()

    def refresh(self) -> None:
        """Redraw the bar (a terminal's elapsed time); nothing elsewhere."""
        if self.tty and not self.quiet:
            self.bar.refresh()

    def close(self) -> None:
        """Finish the report (a terminal's bar is left as it ends)."""
        self.bar.close()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- provenance and the manifest ---------------------------------------------------------------------


def git_revision(start: Optional[Path] = None) -> Optional[dict]:
    """The git commit of the checkout jaxtvfc runs from, or ``None`` outside a git checkout.

    Returns:
        ``{"commit": sha, "dirty": bool}`` (dirty: tracked files differ from the commit).
    """
    here = Path(start) if start is not None else Path(__file__).resolve().parent.parent
    if not (here / ".git").exists():
        return None
    try:
        sha = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=30, check=True).stdout.strip() != ""
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": sha, "dirty": dirty} if sha else None


def precision() -> str:
    """``"float64"`` or ``"float32"`` (JAX's x64 flag)."""
    import jax

    return "float64" if jax.config.read("jax_enable_x64") else "float32"


def now() -> str:
    """UTC time, ISO 8601 to the second."""
    return datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0).isoformat()


def provenance() -> dict:
    """What every manifest records about the software and the machine (no timings).

    Returns:
        ``precision`` and ``x64``; ``versions`` (jaxtvfc, JAX, jaxlib, NumPy, Python); ``git``
        (:func:`git_revision`); ``host`` (name, platform, JAX backend); ``written`` (:func:`now`).
    """
    import importlib.metadata

    import jax
    import numpy as np

    import jaxtvfc

    return {
        "precision": precision(),
        "x64": bool(jax.config.read("jax_enable_x64")),
        "versions": {
            "jaxtvfc": jaxtvfc.__version__,
            "jax": jax.__version__,
            "jaxlib": importlib.metadata.version("jaxlib"),
            "numpy": np.__version__,
            "python": platform.python_version(),
        },
        "git": git_revision(),
        "host": {"name": platform.node(), "platform": platform.platform(), "backend": jax.default_backend()},
        "written": now(),
    }


def new_manifest(command: str, *, started: Optional[str] = None, **fields: Any) -> dict:
    """A manifest: the core every command shares, then the command's own ``fields``.

    The core: ``format`` (:data:`MANIFEST_FORMAT`), ``command`` (the subcommand), ``started``
    (``started``, a :func:`now` taken when the command began; default :func:`now`), ``finished``
    (``None`` until :func:`finish_manifest`), and :func:`provenance`.
    """
    return {"format": MANIFEST_FORMAT, "command": command, "started": now() if started is None else started,
            "finished": None, **provenance(), **fields}


def finish_manifest(manifest: dict, **fields: Any) -> dict:
    """Mark ``manifest`` complete (``finished`` = :func:`now`) and add ``fields``; returns it."""
    manifest.update(fields, finished=now())
    return manifest


def write_manifest(path, manifest: dict) -> None:
    """Write a manifest atomically (strict, indented JSON)."""
    atomic_write_json(path, manifest)


def read_manifest(path, hint: str = "--force starts over") -> Optional[dict]:
    """A manifest, or ``None`` when there is none.

    Raises:
        OutputError: on the file's path when it cannot be read or is not a JSON object (``hint``
            says what to do).
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as err:
        raise OutputError(str(path), f"unreadable manifest ({err}); {hint}") from None
    if not isinstance(doc, dict):
        raise OutputError(str(path), f"unreadable manifest (not a JSON object); {hint}")
    return doc


def file_digest(path) -> str:
    """SHA-256 of a file's bytes (hex)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# Package data: where the shipped scenario files are, in a wheel and in a checkout. The repository
# keeps them in the top-level ``sweeps/`` folder (data only); the wheel ships the same files as the
# package data ``jaxtvfc/data/`` (pyproject maps ``jaxtvfc.data`` to ``sweeps``). An editable install
# imports ``jaxtvfc`` from the checkout, where the files are the checkout's ``sweeps/``.

_CHECKOUT_SWEEPS = Path(__file__).resolve().parent.parent / "sweeps"


def sweeps_dir() -> Path:
    """The folder holding ``examples/`` and ``paper/`` scenario files.

    Returns:
        ``<site-packages>/jaxtvfc/data`` for an installed wheel, ``<checkout>/sweeps`` for an
        editable install or a checkout.

    Raises:
        FileNotFoundError: neither location exists (a broken installation).
    """
    packaged = _importlib_resources.files("jaxtvfc") / "data"
    if packaged.is_dir():
        return Path(str(packaged))  # a plain directory: jaxtvfc is never imported from a zip
    if _CHECKOUT_SWEEPS.is_dir():
        return _CHECKOUT_SWEEPS
    raise FileNotFoundError(
        f"jaxtvfc's scenario files are missing: neither {packaged} (wheel) nor "
        f"{_CHECKOUT_SWEEPS} (checkout) exists; reinstall jaxtvfc"
    )


def scenario_file(name: str) -> Path:
    """A shipped scenario file by its path relative to :func:`sweeps_dir`.

    Args:
        name: e.g. ``"examples/demo.toml"`` or ``"paper/sim_fig3a_no_attack.toml"``.

    Returns:
        The file's path on disk.

    Raises:
        FileNotFoundError: no such shipped file.
    """
    path = sweeps_dir() / name
    if not path.is_file():
        raise FileNotFoundError(f"no shipped scenario file {name!r} in {path.parent}")
    return path
