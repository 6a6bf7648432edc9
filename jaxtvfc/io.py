"""Files the commands write: atomically, deterministically, and with a manifest written last.

Contract (host side only; nothing here touches an array or ``jax.config``):

* **Atomic.** Every output goes through :func:`atomic_path` (or :func:`atomic_write_bytes` /
  :func:`atomic_write_text` / :func:`save_figure`, which use it): the content is written to a
  hidden temporary file in the same directory (``.<name>.<random>.tmp``), flushed to disk, then
  renamed over the target (``os.replace``, atomic on POSIX). A reader therefore sees either the
  old file or the complete new one, never a torn one; a killed process leaves at most a hidden
  ``.tmp`` file, which :func:`remove_stale_temps` clears on the next run. An exception (Ctrl-C
  included) removes the temporary file.
* **Deterministic.** :func:`save_figure` writes PNG without the ``Software`` text chunk and PDF
  with fixed ``Creator``/``Producer`` and no creation/modification dates (SVG: no date and a fixed
  ``svg.hashsalt``), so the same figure gives the same bytes on every run.
* **Complete = manifest present.** A command removes its directory's ``run_info.json`` before it
  writes anything (:func:`begin_outputs`) and writes a new one last (:func:`provenance` holds what
  every manifest records: package, JAX, jaxlib, NumPy and Python versions, precision, platform and
  git revision). A directory without ``run_info.json`` is incomplete.
* **Checked first.** :func:`check_out_dir` refuses an output path that is a file, lies under a
  file, or cannot be created or written, raising :class:`OutputError` (exit 2 in the CLI) before
  any simulation runs.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import subprocess
import tempfile
from collections.abc import Iterator
from importlib import resources as _importlib_resources
from pathlib import Path
from typing import Any, Optional

from jaxtvfc.errors import JaxtvfcError

__all__ = [
    "MANIFEST",
    "OutputError",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "begin_outputs",
    "check_out_dir",
    "file_digest",
    "git_revision",
    "provenance",
    "remove_stale_temps",
    "save_figure",
    "scenario_file",
    "sweeps_dir",
]

MANIFEST = "run_info.json"
"""Written last by every command: its presence marks a complete output directory."""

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


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it to ``path``.

    Write the whole file to the yielded path (any writer: ``open``, pandas, matplotlib with an
    explicit ``format=``, ``np.savez`` on an open file). On leaving the block the file is synced
    and renamed over ``path``; on any exception (``KeyboardInterrupt`` included) it is removed and
    ``path`` is left as it was.
    """
    path = Path(path)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=_TMP_SUFFIX, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600; outputs are ordinary files
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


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


def save_figure(fig, path, *, dpi: int) -> None:
    """Save a matplotlib figure atomically and deterministically (format from the suffix).

    Args:
        fig: the figure (not closed here).
        path: ``*.png``, ``*.pdf`` or ``*.svg``.
        dpi: resolution.
    """
    import matplotlib

    path = Path(path)
    fmt = path.suffix.lstrip(".").lower()
    if fmt not in _FIGURE_METADATA:
        raise ValueError(f"save_figure: unsupported format {fmt!r} ({path.name})")
    with matplotlib.rc_context({"svg.hashsalt": "jaxtvfc"}), atomic_path(path) as tmp:
        fig.savefig(tmp, format=fmt, dpi=dpi, metadata=_FIGURE_METADATA[fmt])


def remove_stale_temps(directory) -> list[Path]:
    """Delete the hidden temporary files a killed run left in ``directory`` (not recursive)."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    stale = [p for p in directory.iterdir() if p.name.startswith(".") and p.name.endswith(_TMP_SUFFIX) and p.is_file()]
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
    return {"commit": sha, "dirty": dirty}


def provenance() -> dict:
    """What every manifest records about the software and the machine (no timings)."""
    import jax
    import importlib.metadata
    import numpy as np

    import jaxtvfc

    return {
        "jaxtvfc": jaxtvfc.__version__,
        "jax": jax.__version__,
        "jaxlib": importlib.metadata.version("jaxlib"),
        "numpy": np.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "backend": jax.default_backend(),
        "x64": bool(jax.config.read("jax_enable_x64")),
        "git": git_revision(),
    }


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
