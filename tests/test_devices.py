"""Host devices (:mod:`jaxtvfc.resources`) and the sharded batch (item 4 of issue 11).

* the rules: ``JAXTVFC_HOST_DEVICES`` first (1 opts out, malformed values are refused naming the
  variable), a device count already in ``XLA_FLAGS`` is kept, else the affinity mask capped by a
  cgroup CPU quota;
* ``import jaxtvfc`` (and its CLI module) does not start JAX's backend, so the entry points can
  still set the flag;
* a batch sharded over two host devices (``jax.shard_map``, a subprocess) gives the same
  summaries, bit for bit, as this process's one device, for independent and common noise.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax.random as jr
import numpy as np
import pytest

from jaxtvfc import resources as _devices
from jaxtvfc import engine
from jaxtvfc.errors import JaxtvfcError

from .test_batch import VARY, _scenario, _variants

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


def _python(code: str, **env) -> str:
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          cwd=REPO, env=dict(os.environ, JAX_PLATFORMS="cpu", **env), timeout=300)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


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


@pytest.mark.slow  # 5 s in the measured default run: out of the few-minute suite
def test_import_does_not_start_the_backend_and_configure_sets_the_flag():
    out = _python("""
        import os
        os.environ.pop("XLA_FLAGS", None)
        import jaxtvfc, jaxtvfc.cli, jaxtvfc.sweep.run
        from jax._src import xla_bridge
        assert not xla_bridge.backends_are_initialized()
        from jaxtvfc.resources import configure_host_devices
        os.environ["JAXTVFC_HOST_DEVICES"] = "3"
        print(configure_host_devices(), os.environ["XLA_FLAGS"])
        import jax
        print(jax.local_device_count())
        print(configure_host_devices())  # too late now: nothing changes
    """)
    assert out.split("\n")[:3] == [f"3 {_devices.FLAG}=3", "3", "None"]


SHARDED = """
import sys
import jax, numpy as np, jax.random as jr
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, ".")
from tests.test_batch import VARY, _scenario, _variants
from jaxtvfc import engine
assert jax.local_device_count() == 2
sc = _scenario(scenario=dict(duration=0.3))
pb = engine.stack_params([s.params for s in _variants(sc, 7)])
out = {}
for mode in ("independent", "common"):
    s = engine.run(sc.config, pb, jr.key(4), vary=VARY, noise=mode, chunks=engine.Chunks(3, jax.devices())).summary
    out.update({f"{mode}.{k}": np.asarray(v) for k, v in s._asdict().items()})
np.savez(sys.argv[1], **out)
"""


@pytest.mark.slow  # 56 s in the measured default run: out of the few-minute suite
def test_two_devices_give_the_same_summaries_bit_for_bit(tmp_path):
    """The chunk of 3 is padded to 4 and split 2 + 2 over two host devices (a subprocess)."""
    path = tmp_path / "two.npz"
    proc = subprocess.run([sys.executable, "-c", SHARDED, str(path)], capture_output=True, text=True, cwd=REPO,
                          env=dict(os.environ, JAX_PLATFORMS="cpu",
                                   XLA_FLAGS=f"{_devices.FLAG}=2"), timeout=600)
    assert proc.returncode == 0, proc.stderr
    two = np.load(path)
    sc = _scenario(scenario=dict(duration=0.3))
    pb = engine.stack_params([s.params for s in _variants(sc, 7)])
    for mode in ("independent", "common"):
        one = engine.run(sc.config, pb, jr.key(4), vary=VARY, noise=mode, chunks=3).summary
        for name, v in one._asdict().items():
            np.testing.assert_array_equal(two[f"{mode}.{name}"], np.asarray(v), err_msg=f"{mode} {name}")
