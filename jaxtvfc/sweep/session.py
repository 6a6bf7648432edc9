r"""One resumable run: a run directory, one manifest, items written atomically, sessions.

Every resumable command runs its work through this module: ``jaxtvfc sweep``
(:func:`jaxtvfc.sweep.run.run_sweep`, chunks of variants), the sensitivity sweep
(:func:`jaxtvfc.sensitivity.sweep_form.run_gradients`, the same chunks under the derivative
kernel) and ``jaxtvfc paper`` (:func:`jaxtvfc.analysis.paper.run_groups`, one item per compiled
group of cases). What they share, and so what is written once here:

* **One manifest.** ``DIR/manifest.json`` (:data:`jaxtvfc.io.SWEEP_MANIFEST`): the core of
  :func:`jaxtvfc.io.new_manifest` (precision, versions, git revision, host, times), the run's
  hash (``spec_hash``: what every item file must carry), its items (``chunks``: ``index, group,
  start, stop``), ``chunk_size`` and one entry per session. Only the calling process writes it,
  always atomically (:func:`jaxtvfc.io.write_manifest`).
* **Items.** ``DIR/chunks/chunk-NNNNNN<suffix>``, one file per item, in an :class:`ItemFormat`
  (Parquet tables for the sweeps, NPZ arrays for ``paper``), each written through
  :func:`jaxtvfc.io.atomic_path` (temporary name, fsync, rename): a file that exists is complete,
  so a crash mid-write loses at most the item being written. A session starts by removing the
  temporaries a killed process left (:meth:`RunDir.clean_temporaries`).
* **One resume rule** (:meth:`RunDir.finished`): an item is finished when its file exists, can
  be read, holds the item's number of rows and names the run's hash; any other file is deleted
  and the item runs again. A directory whose manifest names another run, another precision or
  another chunk size is refused (:func:`open_run`; ``--force`` clears it first), and one whose
  item plan differs from the manifest's is refused (:func:`begin`). Since an item's content
  depends only on (run, item), a resumed run assembles the same bytes as an uninterrupted one.
* **Sessions and one interrupt rule** (:class:`Session`). Each invocation appends a session to the
  manifest (started, ended, executor, devices, skipped, ran, status) and marks it ``"running"``
  before any item runs. It ends ``"complete"`` (:meth:`Session.complete`), ``"failed"`` (an
  ``Exception`` from an item or a write: re-raised as it is) or ``"interrupted"``: the ``stop``
  event was set or ``max_items`` reached (the items in progress finish and are written), or a
  ``KeyboardInterrupt`` or another non-``Exception`` (SIGTERM's, raised by the CLI) reached the
  waiting thread (the items in progress are dropped). Finished items are kept either way and an
  interruption raises :class:`Interrupted`, a ``KeyboardInterrupt``; a process killed outright
  (SIGKILL) leaves its session ``"running"``, which the next session simply follows.
* **One worker-thread runner** (:meth:`Session.run`): items run in at most ``workers`` daemon
  threads (``paper`` overlaps two groups' compiles, the sweeps run one chunk at a time, each
  sharded over the devices) while the calling thread writes the finished items and the manifest
  and waits in short slices, so that a signal's exception reaches it at once. This module
  installs no signal handler and never exits the process: the CLI maps a first Ctrl-C to the
  ``stop`` event, a second one (and SIGTERM) to an exception, and :class:`Interrupted` to exit
  code 130 (:mod:`jaxtvfc.cli.sweep`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import re
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Optional

import numpy as np

from jaxtvfc import io
from jaxtvfc.errors import SweepError

__all__ = [
    "NPZ",
    "STATES",
    "Interrupted",
    "ItemFormat",
    "RunDir",
    "Session",
    "begin",
    "check_settings",
    "open_run",
]

STATES = ("running", "complete", "interrupted", "failed")
"""How a session of the manifest ends (``running`` until it does, or for ever when killed)."""

_POLL_S = 0.2  # the waiting thread's slice: how soon a signal's exception is seen


class Interrupted(KeyboardInterrupt):
    """The run stopped before every item finished; the finished items are on disk (rerun to resume).

    Attributes:
        done: items finished (this session's and earlier ones').
        total: items of the run.
        dropped: an item in progress was abandoned (a ``KeyboardInterrupt`` reached the waiting
            thread) rather than finished (the ``stop`` event, ``max_items``).
    """

    def __init__(self, done: int, total: int, dropped: bool = False):
        self.done, self.total, self.dropped = done, total, dropped
        super().__init__(f"interrupted: {done} of {total} chunks finished")

    def __str__(self) -> str:
        return f"interrupted: {self.done} of {self.total} chunks finished"


# --- item files ------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ItemFormat:
    """How one item's result is stored.

    Attributes:
        suffix: the file suffix (``.parquet``).
        write: ``(path, result, metadata) -> None``, atomic (:func:`jaxtvfc.io.atomic_path`).
        read_meta: ``path -> (rows, metadata)`` (raises on an unreadable file).
        read: ``path -> result``.
    """

    suffix: str
    write: Callable[[Path, Any, dict], None]
    read_meta: Callable[[Path], tuple[int, dict]]
    read: Callable[[Path], Any]


def _write_npz(path: Path, arrays: dict, metadata: dict) -> None:
    data = {k: np.asarray(v) for k, v in arrays.items()}
    data["__meta__"] = np.array(json.dumps(metadata, sort_keys=True))
    with io.atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, allow_pickle=False, **data)


def _read_npz(path: Path) -> dict:
    with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
        return {k: z[k] for k in z.files if k != "__meta__"}


def _read_npz_meta(path: Path) -> tuple[int, dict]:
    """``(rows, metadata)``: rows is the leading length the arrays share (0-d arrays aside; -1
    when they disagree, which the resume rule reads as unfinished)."""
    with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
        meta = json.loads(str(z["__meta__"]))
        lengths = {z[k].shape[0] for k in z.files if k != "__meta__" and z[k].ndim}
    return (lengths.pop() if len(lengths) == 1 else -1), meta


NPZ = ItemFormat(".npz", _write_npz, _read_npz_meta, _read_npz)
"""Items as NumPy arrays: a dict of arrays sharing their leading row axis (and 0-d arrays);
``jaxtvfc paper``'s groups."""


def item_metadata(run_hash: str, item: dict) -> dict:
    """The metadata of an item's file: the run's hash (what a resume checks), its index, group
    and row range."""
    return {"spec_hash": run_hash, "chunk": item["index"], "group": item["group"],
            "rows": [item["start"], item["stop"]]}


# --- the run directory ------------------------------------------------------------------------------


class RunDir:
    """``DIR/`` of one resumable run: ``manifest.json``, ``chunks/`` and the files it ``owns``.

    Args:
        path: the directory.
        fmt: the item files' format (:data:`NPZ`, or the sweep's Parquet chunks,
            :data:`jaxtvfc.sweep.store.PARQUET`).
        owned: file names in ``DIR`` that the run writes (``--force`` removes them; a directory
            holding other files and no manifest is refused).
    """

    def __init__(self, path, fmt: ItemFormat, owned: Sequence[str] = ()):
        self.path = Path(path)
        self.fmt = fmt
        self.owned = (io.SWEEP_MANIFEST, *owned)
        self.chunks = self.path / "chunks"
        self.manifest_path = self.path / io.SWEEP_MANIFEST
        self._item_re = re.compile(r"^chunk-(\d{6})" + re.escape(self.fmt.suffix) + "$")

    def chunk_path(self, index: int) -> Path:
        """The file of item ``index``."""
        return self.chunks / f"chunk-{index:06d}{self.fmt.suffix}"

    def read_manifest(self) -> Optional[dict]:
        """The manifest, or None when there is none (:func:`jaxtvfc.io.read_manifest`)."""
        return io.read_manifest(self.manifest_path, "--force starts over")

    def write_manifest(self, manifest: dict) -> None:
        """Atomically (re)write the manifest (:func:`jaxtvfc.io.write_manifest`)."""
        io.write_manifest(self.manifest_path, manifest)

    def check_usable(self) -> None:
        """Refuse a non-empty directory that is not a run's (it might be someone's data)."""
        if self.path.exists() and not self.path.is_dir():
            raise SweepError("--out", f"{self.path} exists and is not a directory")
        if self.path.is_dir() and not self.manifest_path.exists():
            others = [p.name for p in self.path.iterdir() if p.name not in self.owned + ("chunks",)]
            if others:
                raise SweepError("--out", f"{self.path} is not empty and holds no sweep (no manifest.json): "
                                 f"{', '.join(sorted(others)[:5])}; pick another --out")

    def clear(self) -> None:
        """Remove what a run wrote here (``--force``): its own files and item files only."""
        for name in self.owned:
            with contextlib.suppress(FileNotFoundError):
                (self.path / name).unlink()
        if self.chunks.is_dir():
            for p in self.chunks.iterdir():
                if self._item_re.match(p.name) or io.is_temporary(p):
                    p.unlink()
            with contextlib.suppress(OSError):
                self.chunks.rmdir()

    def clean_temporaries(self) -> None:
        """Remove the temporary files a killed run left behind."""
        for folder in (self.path, self.chunks):
            io.remove_stale_temps(folder)

    def finished(self, items: list[dict], run_hash: str) -> set[int]:
        """The resume rule: indices of the items whose file is complete (readable, the item's
        number of rows, written for ``run_hash``); a file that fails the check is removed."""
        done: set[int] = set()
        if not self.chunks.is_dir():
            return done
        by_index = {c["index"]: c for c in items}
        for p in self.chunks.iterdir():
            m = self._item_re.match(p.name)
            if not m:
                continue
            c = by_index.get(int(m.group(1)))
            try:
                rows, meta = self.fmt.read_meta(p)
            except Exception:  # noqa: BLE001 - an unreadable file is simply not finished
                rows, meta = -1, {}
            if c is not None and rows == c["stop"] - c["start"] and meta.get("spec_hash") == run_hash:
                done.add(c["index"])
            else:
                p.unlink()
        return done

    def write_item(self, item: dict, result: Any, run_hash: str) -> None:
        """Atomically write one item's result with its metadata (:func:`item_metadata`)."""
        self.fmt.write(self.chunk_path(item["index"]), result, item_metadata(run_hash, item))

    def read_items(self, indices) -> list:
        """The items' results, in index order."""
        return [self.fmt.read(self.chunk_path(i)) for i in sorted(indices)]


# --- opening a run -----------------------------------------------------------------------------------


def check_settings(manifest: dict, chunk_size: Optional[int], out) -> None:
    """A run directory resumes only under the precision and chunk size it was started with.

    Raises:
        SweepError: on ``--out`` (another precision) or ``--chunk-size`` (another chunk size).
    """
    if manifest.get("precision") != io.precision():
        raise SweepError("--out", f"{out} was run in {manifest.get('precision')}, this run is {io.precision()}; "
                         "use the same precision to resume, or --force to start over")
    if chunk_size is not None and int(chunk_size) != manifest["chunk_size"]:
        raise SweepError("--chunk-size", f"{out} was started with chunk size {manifest['chunk_size']} and its "
                         "chunk files depend on it; drop --chunk-size to resume, or --force to start over")


def open_run(rd: RunDir, run_hash: str, *, force: bool = False, chunk_size: Optional[int] = None,
             other_run: Optional[Callable[[dict], str]] = None, restart: bool = False) -> Optional[dict]:
    """Open ``rd`` for the run ``run_hash``: its manifest when it holds that run, ``None`` when new.

    Args:
        rd: the run directory.
        run_hash: the run's hash.
        force: clear what a previous run wrote first.
        chunk_size: the chunk size asked for (checked against the manifest's; ``None``: any).
        other_run: ``manifest -> message`` for a manifest of another run (default: a generic one).
        restart: clear a directory that holds another run (or precision) instead of refusing it:
            for a private resume state that nobody else reads (``paper``'s ``.partial``).

    Raises:
        SweepError: a directory that is not a run's, another run, precision or chunk size.
    """
    if force:
        rd.clear()
    rd.check_usable()
    manifest = rd.read_manifest()
    if manifest is None:
        return None
    if restart and (manifest.get("spec_hash") != run_hash or manifest.get("precision") != io.precision()):
        rd.clear()
        return None
    if manifest.get("spec_hash") != run_hash:
        raise SweepError("--out", other_run(manifest) if other_run is not None else
                         f"{rd.path} holds another run (hash {manifest.get('spec_hash')}, this run {run_hash}); "
                         "--force starts over (deleting its results), or pick another --out")
    check_settings(manifest, chunk_size, rd.path)
    return manifest


def begin(rd: RunDir, manifest: Optional[dict], items: list[dict], new: Callable[[], dict]) -> dict:
    """The manifest to run under: ``new()`` (written by the first session) when the directory is
    new, else ``manifest`` once its item plan is checked against ``items``.

    Raises:
        SweepError: on ``--out`` when the manifest's items differ from ``items``.
    """
    if manifest is None:
        rd.path.mkdir(parents=True, exist_ok=True)
        return new()
    if manifest["chunks"] != items:
        raise SweepError("--out", f"{rd.path}: the chunk plan differs from the manifest's (another jaxtvfc "
                         "version?); --force starts over")
    return manifest


# --- a session ---------------------------------------------------------------------------------------


class _Job:
    """One item computing in a daemon thread (a hard stop leaves it behind; the CLI exits at once)."""

    def __init__(self, item: dict, compute: Callable[[dict], Any]):
        self.item, self.value, self.error = item, None, None
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._target, args=(compute,), daemon=True,
                                       name=f"jaxtvfc-item-{item['index']}")
        self.thread.start()

    def _target(self, compute):
        try:
            self.value = compute(self.item)
        except BaseException as err:  # noqa: BLE001 - handed to the waiting thread
            self.error = err
        finally:
            self.done.set()


class Session:
    """One invocation of a resumable run (see the module docstring).

    Creating it removes stale temporaries, applies the resume rule, appends a ``"running"``
    session to the manifest and writes the manifest.

    Args:
        rd: the run directory.
        manifest: the manifest (from :func:`begin`).
        run_hash: the run's hash (every item file carries it).
        items: every item of the run, ``{index, group, start, stop, ...}``.
        executor, devices: recorded in the session entry.
        max_items: run at most this many items, then stop as if interrupted (tests).

    Attributes:
        done: indices finished before this session.
        todo: the items this session runs, in order.
        entry: this session's entry of ``manifest["sessions"]``.
    """

    def __init__(self, rd: RunDir, manifest: dict, run_hash: str, items: list[dict], *,
                 executor: Optional[str] = "local", devices: Optional[int] = None, max_items: Optional[int] = None):
        self.rd, self.manifest, self.run_hash, self.items = rd, manifest, run_hash, items
        rd.clean_temporaries()
        self.done = rd.finished(manifest["chunks"], run_hash)
        todo = [c for c in items if c["index"] not in self.done]
        self.todo = todo if max_items is None else todo[:max_items]
        self.entry: dict[str, Any] = dict(started=io.now(), ended=None, executor=executor, devices=devices,
                                          skipped=len(self.done), ran=0, status="running")
        self._guarded = False
        manifest.setdefault("sessions", []).append(self.entry)
        rd.write_manifest(manifest)

    @property
    def ran(self) -> int:
        """Items this session finished."""
        return int(self.entry["ran"])

    def _end(self, status: str) -> None:
        assert status in STATES, status
        if self.entry["ended"] is not None:  # already ended (complete, or interrupted by check_complete)
            return
        self.entry.update(ended=io.now(), status=status)
        self.rd.write_manifest(self.manifest)

    def item_done(self) -> None:
        """Count one finished item (its file written)."""
        self.entry["ran"] += 1

    @contextlib.contextmanager
    def running(self) -> Iterator["Session"]:
        """The interrupt rule around everything the session does after it started: an
        ``Exception`` ends it ``"failed"`` (re-raised); :class:`Interrupted` (the stop event,
        ``max_items``: :meth:`check_complete`) ends it ``"interrupted"``; another
        ``KeyboardInterrupt`` ends it ``"interrupted"`` and raises :class:`Interrupted` (``dropped``);
        any other ``BaseException`` (SIGTERM's in the CLI) ends it ``"interrupted"`` and is re-raised."""
        self._guarded = True
        try:
            yield self
        except Exception:
            self._end("failed")
            raise
        except BaseException as err:
            self._end("interrupted")
            if isinstance(err, KeyboardInterrupt) and not isinstance(err, Interrupted):
                raise Interrupted(len(self.finished()), len(self.items), dropped=True) from err
            raise
        finally:
            self._guarded = False

    def run(self, compute: Callable[[dict], Any], *, workers: int = 1, stop: Optional[threading.Event] = None,
            on_done: Optional[Callable[[dict, Any], None]] = None) -> None:
        """Run :attr:`todo` in at most ``workers`` threads, writing each result as it finishes
        (inside :meth:`running`).

        Args:
            compute: ``item -> result`` (runs in a worker thread).
            workers: items computed at once.
            stop: when set, no further item starts; those in progress finish and are written.
            on_done: ``(item, result)`` after the item's file is written (progress, logs).
        """
        assert self._guarded, "Session.run runs inside Session.running()"
        queue, live = list(self.todo), []
        while queue or live:
            while queue and len(live) < workers and not (stop is not None and stop.is_set()):
                live.append(_Job(queue.pop(0), compute))
            if not live:
                break
            job = self._wait(live)
            live.remove(job)
            if job.error is not None:
                raise job.error
            self.rd.write_item(job.item, job.value, self.run_hash)
            self.item_done()
            if on_done is not None:
                on_done(job.item, job.value)

    @staticmethod
    def _wait(live: list) -> _Job:
        """The first finished job of ``live``, in short slices (a signal's exception gets through)."""
        while True:
            for job in live:
                if job.done.is_set():
                    return job
            live[0].done.wait(_POLL_S)

    def finished(self) -> set[int]:
        """Indices of the run's finished items (the resume rule, now)."""
        return self.rd.finished(self.manifest["chunks"], self.run_hash)

    def check_complete(self) -> None:
        """Raise :class:`Interrupted` (session ``"interrupted"``) unless every item is finished."""
        n = len(self.finished())
        if n < len(self.items):
            self._end("interrupted")
            raise Interrupted(n, len(self.items))

    def complete(self, **fields: Any) -> None:
        """End the session ``"complete"`` and the run finished (:func:`jaxtvfc.io.finish_manifest`
        with ``fields``)."""
        self.entry.update(ended=io.now(), status="complete")
        io.finish_manifest(self.manifest, **fields)
        self.rd.write_manifest(self.manifest)
