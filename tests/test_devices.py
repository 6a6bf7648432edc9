"""Host devices (:mod:`jaxtvfc.resources`) and the sharded batch (item 4 of issue 11).

* the rules: ``JAXTVFC_HOST_DEVICES`` first (1 opts out, malformed values are refused naming the
  variable), a device count already in ``XLA_FLAGS`` is kept, else the affinity mask capped by a
  cgroup CPU quota;
* ``import jaxtvfc`` (and its CLI module) does not start JAX's backend, so the entry points can
  still set the flag;
* a batch sharded over two host devices (``jax.shard_map``, one subprocess that also runs the
  import check) gives the same summaries, bit for bit, as this process's one device: common noise
  (the scalarized kernel with the shared numbers baked in: what a sweep runs) and, ``slow``,
  independent noise (the ``vmap`` kernel).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxtvfc import host as _devices
from jaxtvfc.errors import JaxtvfcError
from tests.test_batch import BAKED, summary

REPO = Path(__file__).resolve().parents[1]


def _cgroup(tmp_path, text):
    (tmp_path / "cpu.max").write_text(text)
    return tmp_path


def test_rules_env_then_user_flag_then_cores(tmp_path, monkeypatch):
    unlimited = _cgroup(tmp_path, "max 100000\n")
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3})
    assert _devices.available_cores(unlimited) == 4
    assert _devices.requested_devices({}, unlimited) == 4
    assert _devices.requested_devices({"XLA_FLAGS": f"{_devices.FLAG}=3"}, unlimited) is None
    assert _devices.requested_devices({_devices.ENV: "1", "XLA_FLAGS": f"{_devices.FLAG}=3"}, unlimited) == 1
    assert _devices.requested_devices({_devices.ENV: " 2 "}, unlimited) == 2
    for bad in ("0", "-1", "two", "1.5"):
        with pytest.raises(JaxtvfcError, match=_devices.ENV):
            _devices.requested_devices({_devices.ENV: bad}, unlimited)
    # A cgroup quota of 2.5 CPUs allows 2 devices; a quota below one CPU still gives one.
    assert _devices.available_cores(_cgroup(tmp_path, "250000 100000\n")) == 2
    assert _devices.available_cores(_cgroup(tmp_path, "50000 100000\n")) == 1
    # cgroup v1
    v1 = tmp_path / "v1"
    (v1 / "cpu").mkdir(parents=True)
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("300000\n")
    (v1 / "cpu" / "cpu.cfs_period_us").write_text("100000\n")
    assert _devices.available_cores(v1) == 3


_AVX512 = "processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512bw\n\nprocessor\t: 1\nflags\t\t: fpu\n"
_AVX2 = "processor\t: 0\nflags\t\t: fpu sse2 avx2 fma\n"


def test_vector_width_rules_env_then_user_flag_then_cpu():
    """JAXTVFC_VECTOR_WIDTH first (``xla`` leaves XLA's choice), then a width the user put in
    XLA_FLAGS, then 512 bits on AVX-512 CPUs only; a bad value names the variable and the choices."""
    width = _devices.preferred_vector_width
    assert width({}, _AVX512) == 512
    assert width({}, _AVX2) is None
    assert width({}, "") is None  # no /proc/cpuinfo
    assert width({"XLA_FLAGS": f"{_devices.VECTOR_WIDTH_FLAG}=256"}, _AVX512) is None
    assert width({_devices.VECTOR_WIDTH_ENV: "256"}, _AVX512) == 256
    assert width({_devices.VECTOR_WIDTH_ENV: " 512 "}, _AVX2) == 512
    assert width({_devices.VECTOR_WIDTH_ENV: "XLA"}, _AVX512) is None
    for bad in ("128", "wide", "0"):
        with pytest.raises(JaxtvfcError, match=rf"{_devices.VECTOR_WIDTH_ENV}: must be one of 256, 512, xla"):
            width({_devices.VECTOR_WIDTH_ENV: bad}, _AVX512)


def test_configure_process_sets_the_width_once_and_replaces_only_its_own_flag(monkeypatch):
    env = {_devices.ENV: "1", _devices.VECTOR_WIDTH_ENV: "512", "XLA_FLAGS": "--xla_cpu_enable_fast_math=false"}
    monkeypatch.setattr(_devices, "_backend_started", lambda: False)
    assert _devices.configure_process(env) is None  # one device asked for, no count to remove
    assert env["XLA_FLAGS"].split() == ["--xla_cpu_enable_fast_math=false", f"{_devices.VECTOR_WIDTH_FLAG}=512"]
    env[_devices.VECTOR_WIDTH_ENV] = "256"
    _devices.configure_process(env)
    assert env["XLA_FLAGS"].split() == ["--xla_cpu_enable_fast_math=false", f"{_devices.VECTOR_WIDTH_FLAG}=256"]
    env[_devices.VECTOR_WIDTH_ENV] = "xla"
    _devices.configure_process(env)  # XLA's own choice: the width the user's flags hold stays
    assert env["XLA_FLAGS"].split()[-1] == f"{_devices.VECTOR_WIDTH_FLAG}=256"
    monkeypatch.setattr(_devices, "_backend_started", lambda: True)
    env[_devices.VECTOR_WIDTH_ENV] = "512"
    _devices.configure_process(env)  # too late: nothing changes
    assert env["XLA_FLAGS"].split()[-1] == f"{_devices.VECTOR_WIDTH_FLAG}=256"



# The child: the import check first (no JAX array may exist before configure_host_devices), then
# the batch of tests/test_batch.py in one chunk split 35 + 35 over the two devices, under the
# noise modes named on its command line.
CHILD = """
import os, sys
import jaxtvfc, jaxtvfc.cli, jaxtvfc.sweep.run
from jax._src import xla_bridge
print(xla_bridge.backends_are_initialized())
from jaxtvfc.resources import configure_host_devices
os.environ["JAXTVFC_HOST_DEVICES"] = "2"
print(configure_host_devices(), os.environ["XLA_FLAGS"])
import jax
jax.config.update("jax_enable_x64", True)
print(jax.local_device_count())
print(configure_host_devices())  # too late now: nothing changes
from jaxtvfc.resources import enable_compile_cache
enable_compile_cache()  # as tests/conftest.py does: JAXTVFC_XLA_CACHE (CI) set, a rerun loads the kernels
import numpy as np
from jaxtvfc import engine
from tests.test_batch import B, KEY, VARY, batch, scenario
from tests.test_devices import KINDS
out = {}
for noise in sys.argv[2:]:
    s = engine.run(scenario().config, batch(), KEY, vary=VARY, noise=noise, engine=KINDS[noise],
                   chunks=engine.Chunks(B, jax.devices())).summary
    out.update({f"{noise}.{k}": np.asarray(v) for k, v in s._asdict().items()})
np.savez(sys.argv[1], **out)
"""

# The kernel of each noise mode, as in tests/test_batch.py: common noise the scalarized kernel with
# the shared numbers baked in (what a sweep runs, sharded over every local device), independent
# noise the vmap kernel (the engine's choice for this small batch, named so that its element count
# is not traced).
KINDS = {"common": BAKED, "independent": "vmap"}


def _two_devices(tmp_path, *modes):
    """The child's printed lines, the XLA_FLAGS it started with, and its summaries on two devices.
    While it runs, this process computes its one-device summaries (cached for the tests that
    compare them: the two compiles overlap)."""
    path = tmp_path / "two.npz"
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(_devices.FLAG))
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=flags)
    env.pop(_devices.ENV, None)
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path), *modes], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO, env=env)
    try:
        for noise in modes:
            summary(noise, KINDS[noise])
        out, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    return out.splitlines(), flags, np.load(path)


def _assert_same_as_one_device(two, noise):
    """One chunk of 70 split 35 + 35 over two host devices equals one device's 72 lanes."""
    one = summary(noise, KINDS[noise])
    for name, v in one._asdict().items():
        np.testing.assert_array_equal(two[f"{noise}.{name}"], np.asarray(v), err_msg=f"{noise} {name}")


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory):
    return _two_devices(tmp_path_factory.mktemp("devices"), "common")


def test_import_does_not_start_the_backend_and_configure_sets_the_flag(two_devices):
    lines, flags, _ = two_devices
    assert lines[:4] == ["False", f"2 {' '.join(flags.split() + [f'{_devices.FLAG}=2'])}", "2", "None"]


def test_two_devices_give_the_same_summaries_bit_for_bit(two_devices):
    """Common noise (the twin groups replicated on both devices, the gather indices split)."""
    _assert_same_as_one_device(two_devices[2], "common")


@pytest.mark.slow  # a second child process and its compile (~8 s): the common-noise case above is the default
def test_two_devices_give_the_same_summaries_bit_for_bit_independent_noise(tmp_path):
    """Independent noise (the per-variant keys and the per-variant twins split over the devices)."""
    _assert_same_as_one_device(_two_devices(tmp_path, "independent")[2], "independent")
