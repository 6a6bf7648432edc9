"""The one resumable-run session (:mod:`jaxtvfc.sweep.session`) under its three users.

The same rules for ``jaxtvfc sweep``, the sensitivity sweep and ``jaxtvfc paper`` (its NPZ
items): an interruption (a real SIGINT delivered to the process while a chunk runs, or the stop
event) keeps the finished items and records the session as interrupted, a crash while an item
file is written loses nothing, and the resumed run's table is byte-identical to an uninterrupted
one. The checks over a chunked run are written once here (:func:`sigint_mid_chunk`,
:func:`crash_mid_write`) and run by ``tests/test_sweep_run.py`` and
``tests/test_sensitivity_sweep.py`` on their own module fixtures (their compiled kernels and
uninterrupted runs); the real ``jaxtvfc`` subprocesses under SIGINT are there too (sweep,
sensitivity sweep) and in ``tests/test_reliability.py`` (paper). Here: paper's NPZ items and
the rule that library code installs no signal handler.
"""

from __future__ import annotations

import _thread
import json
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from jaxtvfc.sensitivity import sweep_form
from jaxtvfc.sweep import pipeline, run, session, store

@pytest.fixture
def sigint_to_main():
    """SIGINT raises KeyboardInterrupt in this (main) thread, as under a terminal, for the test."""
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signals reach the main thread only")
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def sessions(out: Path) -> list:
    """The sessions of a run directory's manifest."""
    return json.loads((out / "manifest.json").read_text())["sessions"]


def sigint_mid_chunk(fn, module, name: str, n: int, reference: Path, out: Path, monkeypatch) -> None:
    """A SIGINT while the second chunk computes: ``fn(out)`` raises Interrupted (the chunk
    dropped), the first chunk's file is kept, the session reads ``interrupted``; the rerun runs
    the other ``n - 1`` and writes the table.parquet bytes of the uninterrupted run in ``reference``.

    Args:
        fn: ``out -> result`` (a run with ``ran`` and ``skipped``).
        module, name: where the run looks up its chunk function (patched to send the signal).
        n: the run's chunks.
    """
    original = getattr(module, name)
    calls = []

    def chunk(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            _thread.interrupt_main(signal.SIGINT)  # the signal arrives while the kernel runs
            time.sleep(1.0)
        return original(*a, **k)

    monkeypatch.setattr(module, name, chunk)
    with pytest.raises(session.Interrupted) as info:
        fn(out)
    assert (info.value.done, info.value.total, info.value.dropped) == (1, n, True)
    assert isinstance(info.value, KeyboardInterrupt)
    assert [s["status"] for s in sessions(out)] == ["interrupted"] and sessions(out)[0]["ended"]
    assert sorted(p.name for p in (out / "chunks").iterdir()) == ["chunk-000000.parquet"]
    monkeypatch.setattr(module, name, original)
    res = fn(out)
    assert (res.ran, res.skipped) == (n - 1, 1)
    assert [s["status"] for s in sessions(out)] == ["interrupted", "complete"]
    assert (out / "table.parquet").read_bytes() == (reference / "table.parquet").read_bytes()


def crash_mid_write(fn, n: int, reference: Path, out: Path, monkeypatch) -> None:
    """The disk fills while the last chunk's file is written: ``fn(out)`` fails (``failed``), the
    finished files are intact and equal the reference's, no temporary or torn file is left; a file
    torn by a writer that is not atomic, and a killed writer's temporary, are removed and redone by
    the resume, whose table is byte-identical to the reference's."""
    write, last = store.write_parquet, f"chunk-{n - 1:06d}.parquet"

    def full_disk(path, df, metadata=None):
        if Path(path).name == last:
            with store.io.atomic_path(path) as tmp:
                tmp.write_bytes(b"PAR1 half a file")
                raise OSError(28, "No space left on device")
        write(path, df, metadata)

    monkeypatch.setattr(store, "write_parquet", full_disk)
    with pytest.raises(OSError, match="No space"):
        fn(out)
    monkeypatch.setattr(store, "write_parquet", write)
    assert [s["status"] for s in sessions(out)] == ["failed"]
    files = sorted(p.name for p in (out / "chunks").iterdir())
    assert files == [f"chunk-{i:06d}.parquet" for i in range(n - 1)], files  # whole files only
    ref = reference / "chunks"
    assert all((out / "chunks" / f).read_bytes() == (ref / f).read_bytes() for f in files)
    torn = (ref / "chunk-000000.parquet").read_bytes()
    (out / "chunks" / "chunk-000000.parquet").write_bytes(torn[: len(torn) // 2])  # a torn file
    (out / "chunks" / f".{last}.abc.tmp").write_bytes(b"killed mid-write")
    res = fn(out)
    assert (res.ran, res.skipped) == (2, n - 2)
    assert not [p for p in out.rglob("*.tmp")]
    assert (out / "table.parquet").read_bytes() == (reference / "table.parquet").read_bytes()


# --- the session itself, with paper's NPZ items ----------------------------------------------------------


def _items(n: int) -> list[dict]:
    return [dict(index=i, group=i, start=0, stop=3 + i) for i in range(n)]


def _npz_run(path: Path, run_hash: str, stop_after=None, restart=False):
    """A paper-like run of 4 NPZ items (item i: rows of i), stopping after ``stop_after`` items."""
    rd = session.RunDir(path, fmt=session.NPZ)
    items = _items(4)
    manifest = session.begin(rd, session.open_run(rd, run_hash, restart=restart), items,
                             lambda: dict(spec_hash=run_hash, precision=session.io.precision(), chunks=items,
                                          chunk_size=None, sessions=[], finished=None))
    s = session.Session(rd, manifest, run_hash, items)
    computed: list[int] = []
    stop = threading.Event()

    def compute(item):
        computed.append(item["index"])
        if stop_after is not None and len(computed) >= stop_after:
            stop.set()
        return {"x": np.full((item["stop"], 2), float(item["index"])), "wall_s": np.asarray(0.5)}

    with s.running():
        s.run(compute, workers=2, stop=stop)
        s.check_complete()
        s.complete()
    return rd, computed


def test_npz_items_follow_the_same_resume_and_interrupt_rules(tmp_path):
    """Paper's items (NPZ, two workers): the stop event ends the session interrupted after the
    items in progress; a rerun runs only the rest; a torn item is redone; another run's state is
    refused, or cleared under ``restart`` (paper's private ``.partial``)."""
    with pytest.raises(session.Interrupted) as info:
        _npz_run(tmp_path, "run-a", stop_after=1)
    assert not info.value.dropped and 1 <= info.value.done < 4
    done = info.value.done
    rd, computed = _npz_run(tmp_path, "run-a")
    assert len(computed) == 4 - done
    assert [s["status"] for s in json.loads(rd.manifest_path.read_text())["sessions"]] == ["interrupted", "complete"]
    got = rd.read_items(range(4))
    assert [float(g["x"][0, 0]) for g in got] == [0, 1, 2, 3] and [g["x"].shape[0] for g in got] == [3, 4, 5, 6]
    path = rd.chunk_path(2)
    path.write_bytes(path.read_bytes()[:40])  # torn
    assert rd.finished(_items(4), "run-a") == {0, 1, 3} and not path.exists()
    with pytest.raises(session.SweepError, match="another run"):
        _npz_run(tmp_path, "run-b")
    rd, computed = _npz_run(tmp_path, "run-b", restart=True)
    assert sorted(computed) == [0, 1, 2, 3]


def test_library_code_installs_no_signal_handler_and_never_exits():
    """The library's run modules neither touch signal handlers nor exit the process (the CLI does)."""
    import inspect

    import jaxtvfc.analysis.paper as paper

    for mod in (session, run, pipeline, store, sweep_form, paper):
        src = inspect.getsource(mod)
        assert "signal.signal" not in src and "os._exit" not in src and "sys.exit" not in src, mod.__name__
