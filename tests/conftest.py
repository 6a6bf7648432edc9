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
