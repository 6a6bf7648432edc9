"""The XLA persistent compilation cache: off by default, keyed by the CPU when on.

Entry points only (``jaxtvfc run``, ``jaxtvfc sweep`` and ``jaxtvfc paper``; not ``jaxtvfc bench``, which measures
compile times; scripts may call :func:`enable_compile_cache` too); the library never touches
``jax.config``.

Why off by default. A cached executable is machine code for the CPU that compiled it. With
JAX/jaxlib 0.10.1 on CPU:

* on hosts whose LLVM tuning adds ``+prefer-no-gather``/``+prefer-no-scatter`` (AVX-512 Intel,
  e.g. Cascade Lake) *every* cached entry is rejected on reload, each with a log line "cpu_aot_loader
  ... Machine type used for XLA:CPU compilation doesn't match ... could lead to execution errors
  such as SIGILL" (jax-ml/jax#38445, openxla/xla#44565): the cache costs disk and prints 14-18
  alarming lines per run while saving nothing;
* a cache directory shared between machines (a network home, a copied container) would hand one
  CPU's code to another.

Where it does work (here, an AMD EPYC: ``jaxtvfc paper --quick`` 64 s cold -> 37 s warm) it is one
environment variable away, and then its directory is keyed by this CPU's identity (model name and
feature flags from ``/proc/cpuinfo``, the machine type) and the JAX/jaxlib versions, so an entry
written on one CPU is never read on another.

``JAXTVFC_XLA_CACHE``: unset, ``0``, ``off``: no cache (default); ``1``, ``on``: on, under
``~/.cache/jaxtvfc/xla``; any other value: on, under that directory. The entries go to
``<root>/<machine>-<key>/``. Clear it with ``rm -rf ~/.cache/jaxtvfc/xla``.
"""

from __future__ import annotations

import hashlib
import os
import platform
from pathlib import Path
from typing import Optional

__all__ = ["ENV", "DEFAULT_ROOT", "cache_dir", "cpu_fingerprint", "enable_compile_cache"]

ENV = "JAXTVFC_XLA_CACHE"
DEFAULT_ROOT = Path.home() / ".cache" / "jaxtvfc" / "xla"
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

    value = os.environ.get(ENV, "") if setting is None else setting
    if value.strip().lower() in _OFF:
        return None
    root = DEFAULT_ROOT if value.strip().lower() in _ON else Path(value)
    where = cache_dir(root)
    where.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return str(where)
