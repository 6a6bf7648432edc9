"""Test configuration: double precision and strict promotion before jaxtvfc is imported (STYLE D18),
and the fixtures several test files share."""

import argparse
import os

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")

if os.environ.get("JAXTVFC_XLA_CACHE", "").strip():
    # .ci/run points the whole run (both suites, their xdist workers, every CLI subprocess) at one
    # temporary persistent compilation cache: a kernel compiled by one process is loaded by the next.
    from jaxtvfc.resources import enable_compile_cache

    enable_compile_cache()


@pytest.fixture(scope="session")
def paper_quick(tmp_path_factory):
    """One ``jaxtvfc paper --quick`` (2 seeds) run in this process and shared by every test that
    reads its outputs: ``(out directory, the in-memory results of jaxtvfc.analysis.paper.run)``.
    Read it, never write into it."""
    from jaxtvfc.analysis import paper

    import time

    out = tmp_path_factory.mktemp("paper_quick")
    t0 = time.perf_counter()
    res = paper.run(argparse.Namespace(out=str(out), quick=True, seeds=2), log=lambda *a, **k: None)
    res["fixture_wall_s"] = time.perf_counter() - t0
    return out, res


MAX_MAPPINGS = 30_000  # of vm.max_map_count's usual 65,530


def _mappings() -> int:
    try:
        with open("/proc/self/maps") as maps:
            return sum(1 for _ in maps)
    except OSError:  # not Linux: no such limit to watch
        return 0


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_code():
    """Release compiled code between test modules once the process maps much of it.

    XLA:CPU maps every compiled executable's code into the process (several mappings each). One
    pytest process compiling the kernels of ~800 tests passed the kernel's ``vm.max_map_count``
    (65,530 here) around ``tests/test_precision.py`` and aborted inside LLVM (``Fatal Python error:
    Aborted``, pytest exit 134; measured: 2,100 mappings after test_api, 51,000 after
    test_estimator). Past :data:`MAX_MAPPINGS`, JAX's caches and the package's memoized compiled
    functions are dropped after the module (a clear after every module would also drop the small
    eager kernels every module shares, and recompile them each time).
    """
    yield
    if _mappings() < MAX_MAPPINGS:
        return
    import gc
    import sys

    jax.clear_caches()
    for name, mod in list(sys.modules.items()):
        if mod is None or not (name.startswith("jaxtvfc") or name.startswith("analysis")):
            continue
        for obj in list(vars(mod).values()):
            clear = getattr(obj, "cache_clear", None)
            if callable(clear) and getattr(obj, "__module__", None) == name:
                clear()
    gc.collect()


def pytest_runtest_logreport(report):
    """``JAXTVFC_TEST_TIMES=FILE``: append each test phase's duration as it ends (a suite stopped
    by a timeout still leaves its timings; pytest's ``--durations`` prints only at the end)."""
    import os

    path = os.environ.get("JAXTVFC_TEST_TIMES")
    if path and "PYTEST_XDIST_WORKER" not in os.environ:  # under xdist the controller writes each once
        with open(path, "a") as f:
            f.write(f"{report.duration:.2f}\t{report.when}\t{report.outcome}\t{report.nodeid}\n")
