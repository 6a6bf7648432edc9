r"""Process set-up of the entry points: host devices, the SIMD width, the compile cache.

What ``jaxtvfc.cli.main`` and the ``python -m`` analysis scripts set up before JAX's backend
starts (library code never calls these, STYLE D17); re-exported by :mod:`jaxtvfc.resources`,
whose other half is the memory model:

* **Host devices** (:func:`configure_host_devices`): one host device per core (below).
* **SIMD width** (:func:`preferred_vector_width`): on a CPU with AVX-512 the entry points ask
  XLA's CPU code generator for 512-bit vectors (``JAXTVFC_VECTOR_WIDTH`` overrides), set with the
  host devices by :func:`configure_process`.
* **Compile cache** (:func:`enable_compile_cache`): XLA's persistent compilation cache, off by
  default and keyed by this CPU when on (section "The compile cache" below).

XLA's CPU backend gives a process one device, which the batch engine keeps busy on about one
core. With ``--xla_force_host_platform_device_count=n`` in ``XLA_FLAGS`` it exposes n host
devices instead, and :func:`jaxtvfc.engine.run` shards a large chunk over them
(``jax.shard_map``), one core each. The flag is read once, when the backend initialises (the
first array or ``jax.devices()`` call), so it must be set before that: ``import jaxtvfc`` does
not initialise the backend (tested), and the entry points (``jaxtvfc.cli.main``, the
``python -m`` analysis scripts) call :func:`configure_process` (which calls it) first.

Rules, in order:

1. ``JAXTVFC_HOST_DEVICES=n`` (a positive integer) asks for n devices; ``1`` opts out.
2. A device count already in ``XLA_FLAGS`` (the user's own setting) is left as it is.
3. Otherwise n is the number of cores this process may use: the CPU affinity mask
   (``os.sched_getaffinity``), capped by a cgroup CPU quota (``cpu.max`` of cgroup v2, or
   ``cpu.cfs_quota_us / cpu.cfs_period_us`` of v1) rounded down, at least 1.

Nothing is set when n is 1, or once the backend has started (then it is too late: a warning
would be noise, the process simply keeps its devices). Library code never calls this (STYLE D17).
"""

from __future__ import annotations

import hashlib
import math
import os
import platform
import sys
from pathlib import Path
from typing import Optional

from jaxtvfc.errors import JaxtvfcError

__all__ = [
    "ENV",
    "FLAG",
    "VECTOR_WIDTHS",
    "VECTOR_WIDTH_ENV",
    "VECTOR_WIDTH_FLAG",
    "XLA_CACHE_ENV",
    "XLA_CACHE_ROOT",
    "available_cores",
    "cache_dir",
    "configure_host_devices",
    "configure_process",
    "cpu_fingerprint",
    "enable_compile_cache",
    "preferred_vector_width",
    "requested_devices",
]

ENV = "JAXTVFC_HOST_DEVICES"
"""Environment variable: the number of host devices to create (``1`` opts out)."""

FLAG = "--xla_force_host_platform_device_count"
"""The XLA flag that sets the number of host (CPU) devices."""


def _cgroup_quota(root: Path = Path("/sys/fs/cgroup")) -> Optional[float]:
    """CPUs allowed by a cgroup CPU quota (v2 ``cpu.max``, v1 CFS), or None when unlimited/unknown."""
    try:
        quota, period = (root / "cpu.max").read_text().split()[:2]
        return None if quota == "max" else int(quota) / int(period)
    except (OSError, ValueError):
        pass
    try:
        quota_us = int((root / "cpu" / "cpu.cfs_quota_us").read_text())
        period_us = int((root / "cpu" / "cpu.cfs_period_us").read_text())
        return None if quota_us <= 0 or period_us <= 0 else quota_us / period_us
    except (OSError, ValueError):
        return None


def available_cores(cgroup_root: Path = Path("/sys/fs/cgroup")) -> int:
    """Cores this process may run on: its affinity mask, capped by a cgroup CPU quota (>= 1)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        cores = os.cpu_count() or 1
    quota = _cgroup_quota(cgroup_root)
    if quota is not None:
        cores = min(cores, math.floor(quota))
    return max(1, cores)


def requested_devices(environ=os.environ, cgroup_root: Path = Path("/sys/fs/cgroup")) -> Optional[int]:
    """The host device count the rules above choose, or None when ``XLA_FLAGS`` already sets one.

    Raises:
        JaxtvfcError: ``JAXTVFC_HOST_DEVICES`` is not a positive integer (names the variable).
    """
    text = environ.get(ENV, "").strip()
    if text:
        try:
            n = int(text)
        except ValueError:
            n = 0
        if n < 1:
            raise JaxtvfcError(f"{ENV}: must be a positive integer (1 = one device, no sharding), got {text!r}")
        return n
    if FLAG in environ.get("XLA_FLAGS", ""):
        return None
    return available_cores(cgroup_root)


def _backend_started() -> bool:
    """Whether JAX's backends are already initialised in this process (then flags are too late)."""
    if "jax" not in sys.modules:
        return False
    from jax._src import xla_bridge  # no public query; the function exists since JAX 0.4

    return bool(xla_bridge.backends_are_initialized())


def configure_host_devices(environ=os.environ) -> Optional[int]:
    """Put one host device per available core into ``XLA_FLAGS`` (rules in the module docstring).

    Call it at the start of an entry point, before any JAX array exists. An explicit
    ``JAXTVFC_HOST_DEVICES`` replaces a device count already in ``XLA_FLAGS``; otherwise the
    user's ``XLA_FLAGS`` wins. Child processes (Dask workers, subprocesses) inherit the setting.

    Returns:
        The device count set, or None when nothing was changed.

    Raises:
        JaxtvfcError: a malformed ``JAXTVFC_HOST_DEVICES``.
    """
    n = requested_devices(environ)
    if n is None or _backend_started():
        return None
    flags = [f for f in environ.get("XLA_FLAGS", "").split() if not f.startswith(FLAG)]
    if n > 1:
        flags.append(f"{FLAG}={n}")
    elif len(flags) == len(environ.get("XLA_FLAGS", "").split()):
        return None  # one device and no count to remove: nothing to do
    environ["XLA_FLAGS"] = " ".join(flags)
    return n


VECTOR_WIDTH_ENV = "JAXTVFC_VECTOR_WIDTH"
"""Environment variable: the SIMD width XLA's CPU code generator prefers (``256``, ``512``, or
``xla`` for XLA's own choice); unset: :func:`preferred_vector_width`'s rule."""

VECTOR_WIDTH_FLAG = "--xla_cpu_prefer_vector_width"
"""The XLA flag that sets the preferred SIMD width (bits) of the CPU code generator."""

VECTOR_WIDTHS = ("256", "512", "xla")
"""The values :data:`VECTOR_WIDTH_ENV` accepts."""


def _cpu_flags(cpuinfo: Optional[str] = None) -> frozenset:
    """The first processor's feature flags in ``/proc/cpuinfo`` (empty where there is none)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text(errors="replace")
        except OSError:
            return frozenset()
    for line in cpuinfo.splitlines():
        name, _, value = line.partition(":")
        if name.strip().lower() in ("flags", "features"):
            return frozenset(value.split())
    return frozenset()


def preferred_vector_width(environ=os.environ, cpuinfo: Optional[str] = None) -> Optional[int]:
    """The SIMD width (bits) to ask XLA's CPU code generator for, or None to leave XLA's default.

    Rules, in order: ``JAXTVFC_VECTOR_WIDTH`` (``256``, ``512``; ``xla``: None); a width already
    in ``XLA_FLAGS`` (the user's own) is left (None); else 512 on a CPU with AVX-512 (``avx512f``),
    else None (XLA's default is 256 bits where AVX-512 exists, to spare Intel's clock drop).

    Measured on a 2-core AMD EPYC (Zen 4, AVX-512), the headline kernel (B = 16,384, 2 host
    devices, 300 steps; pairs of runs side by side): float64 +19 % and +23 %, float32 +26 % and
    +6 %; independent noise float64 +3 %; N = 96 on ``vmap`` -3 %; every summary bit-identical
    (the elementwise loops only run wider; docs/bench.md, "Vector width"). ``jaxtvfc bench``
    measures both widths side by side on the machine it runs on.

    Raises:
        JaxtvfcError: ``JAXTVFC_VECTOR_WIDTH`` is not one of :data:`VECTOR_WIDTHS`.
    """
    text = environ.get(VECTOR_WIDTH_ENV, "").strip().lower()
    if text:
        if text not in VECTOR_WIDTHS:
            raise JaxtvfcError(f"{VECTOR_WIDTH_ENV}: must be one of {', '.join(VECTOR_WIDTHS)} (bits, or xla "
                               f"for XLA's own choice), got {environ.get(VECTOR_WIDTH_ENV)!r}")
        return None if text == "xla" else int(text)
    if VECTOR_WIDTH_FLAG in environ.get("XLA_FLAGS", ""):
        return None
    return 512 if "avx512f" in _cpu_flags(cpuinfo) else None


def configure_process(environ=os.environ) -> Optional[int]:
    """An entry point's process set-up: :func:`configure_host_devices`, then the preferred SIMD
    width (:func:`preferred_vector_width`) into ``XLA_FLAGS`` (a width set by
    ``JAXTVFC_VECTOR_WIDTH`` replaces one there). Nothing changes once the backend has started.

    Returns:
        The device count set, or None (as :func:`configure_host_devices`).

    Raises:
        JaxtvfcError: a malformed ``JAXTVFC_HOST_DEVICES`` or ``JAXTVFC_VECTOR_WIDTH``.
    """
    n = configure_host_devices(environ)
    width = preferred_vector_width(environ)
    if width is not None and not _backend_started():
        flags = [f for f in environ.get("XLA_FLAGS", "").split() if not f.startswith(VECTOR_WIDTH_FLAG)]
        environ["XLA_FLAGS"] = " ".join(flags + [f"{VECTOR_WIDTH_FLAG}={width}"])
    return n


# ----------------------------------------------------------------------------------------------
# The compile cache
# ----------------------------------------------------------------------------------------------
# The XLA persistent compilation cache: off by default, keyed by the CPU when on.
#
# Entry points only (``jaxtvfc run``, ``jaxtvfc sweep`` and ``jaxtvfc paper``; not ``jaxtvfc bench``, which measures
# compile times; scripts may call :func:`enable_compile_cache` too); the library never touches
# ``jax.config``.
#
# Why off by default. A cached executable is machine code for the CPU that compiled it. With
# JAX/jaxlib 0.10.1 on CPU:
#
# * on hosts whose LLVM tuning adds ``+prefer-no-gather``/``+prefer-no-scatter`` (AVX-512 Intel,
#   e.g. Cascade Lake) *every* cached entry is rejected on reload, each with a log line "cpu_aot_loader
#   ... Machine type used for XLA:CPU compilation doesn't match ... could lead to execution errors
#   such as SIGILL" (jax-ml/jax#38445, openxla/xla#44565): the cache costs disk and prints 14-18
#   alarming lines per run while saving nothing;
# * a cache directory shared between machines (a network home, a copied container) would hand one
#   CPU's code to another.
#
# Where it does work (here, an AMD EPYC: ``jaxtvfc paper --quick`` 64 s cold -> 37 s warm) it is one
# environment variable away, and then its directory is keyed by this CPU's identity (model name and
# feature flags from ``/proc/cpuinfo``, the machine type) and the JAX/jaxlib versions, so an entry
# written on one CPU is never read on another.
#
# ``JAXTVFC_XLA_CACHE``: unset, ``0``, ``off``: no cache (default); ``1``, ``on``: on, under
# ``~/.cache/jaxtvfc/xla``; any other value: on, under that directory. The entries go to
# ``<root>/<machine>-<key>/``. Clear it with ``rm -rf ~/.cache/jaxtvfc/xla``.

XLA_CACHE_ENV = "JAXTVFC_XLA_CACHE"
"""Environment variable: unset/``0``/``off``: no cache; ``1``/``on``: :data:`XLA_CACHE_ROOT`; else a directory."""

XLA_CACHE_ROOT = Path.home() / ".cache" / "jaxtvfc" / "xla"
"""Where ``JAXTVFC_XLA_CACHE=1`` keeps the cache (one keyed subdirectory per CPU and JAX version)."""

_OFF = ("", "0", "off", "no", "false", "none")
_ON = ("1", "on", "yes", "true", "default")


def _cpu_identity(cpuinfo: Optional[str] = None) -> str:
    """Model name and feature flags of the first processor listed in ``/proc/cpuinfo``."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text(errors="replace")
        except OSError:
            cpuinfo = ""
    keep = ("model name", "flags", "features", "cpu implementer", "cpu part", "vendor_id", "isa")
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        if not line.strip():
            if fields:
                break  # first processor only: they are identical on one host
            continue
        name, _, value = line.partition(":")
        name = name.strip().lower()
        if name in keep:
            value = value.strip()
            if name in ("flags", "features"):
                value = " ".join(sorted(value.split()))
            fields[name] = value
    if not fields:  # no /proc/cpuinfo (macOS, ...): what the platform module knows
        fields["processor"] = platform.processor()
    return "\n".join(f"{k}={v}" for k, v in sorted(fields.items()))


def cpu_fingerprint(cpuinfo: Optional[str] = None) -> str:
    """A short key of this CPU and the JAX/jaxlib versions (16 hex digits).

    Args:
        cpuinfo: the text of ``/proc/cpuinfo`` (default: read it).
    """
    import jax
    import importlib.metadata

    text = "\n".join([platform.machine(), _cpu_identity(cpuinfo), f"jax={jax.__version__}",
                      f"jaxlib={importlib.metadata.version('jaxlib')}"])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def cache_dir(root, fingerprint: Optional[str] = None) -> Path:
    """The keyed cache directory ``<root>/<machine>-<fingerprint>``."""
    return Path(root).expanduser() / f"{platform.machine() or 'cpu'}-{fingerprint or cpu_fingerprint()}"


def enable_compile_cache(setting: Optional[str] = None) -> Optional[str]:
    """Turn the persistent cache on as ``JAXTVFC_XLA_CACHE`` (or ``setting``) says.

    Call before the first compilation.

    Returns:
        The keyed cache directory in use, or ``None`` when the cache is off.
    """
    import jax

    value = os.environ.get(XLA_CACHE_ENV, "") if setting is None else setting
    if value.strip().lower() in _OFF:
        return None
    root = XLA_CACHE_ROOT if value.strip().lower() in _ON else Path(value)
    where = cache_dir(root)
    where.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return str(where)
