"""Test configuration: double precision and strict promotion before jaxtvfc is imported (STYLE D18),
and the fixtures several test files share."""

import argparse

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture(scope="session")
def paper_quick(tmp_path_factory):
    """One ``jaxtvfc paper --quick`` (2 seeds) run in this process and shared by every test that
    reads its outputs: ``(out directory, the in-memory results of jaxtvfc.analysis.paper.run)``.
    Read it, never write into it."""
    from jaxtvfc.analysis import paper

    out = tmp_path_factory.mktemp("paper_quick")
    res = paper.run(argparse.Namespace(out=str(out), quick=True, seeds=2), log=lambda *a, **k: None)
    return out, res


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_code():
    """Each test module starts with empty compilation caches.

    XLA:CPU maps every compiled executable's code into the process (several mappings each). One
    pytest process compiling the kernels of ~800 tests passed the kernel's ``vm.max_map_count``
    (65,530 here) around ``tests/test_precision.py`` and aborted inside LLVM (``Fatal Python error:
    Aborted``, pytest exit 134). Dropping JAX's caches and the package's memoized compiled
    functions after each module releases them (measured: the mapping count stays near its
    one-module level instead of growing ~60,000 over the suite).
    """
    yield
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
