r"""One host device per core, set up by the entry points before JAX's backend starts.

XLA's CPU backend gives a process one device, which the batch engine keeps busy on about one
core. With ``--xla_force_host_platform_device_count=n`` in ``XLA_FLAGS`` it exposes n host
devices instead, and :func:`jaxtvfc.engine.batch.run_batch_fast` shards a large chunk over them
(``jax.shard_map``), one core each. The flag is read once, when the backend initialises (the
first array or ``jax.devices()`` call), so it must be set before that: ``import jaxtvfc`` does
not initialise the backend (tested), and the entry points (``jaxtvfc.cli.main``, the
``python -m`` analysis scripts) call :func:`configure_host_devices` first.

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

import math
import os
import sys
from pathlib import Path
from typing import Optional

from jaxtvfc.errors import JaxtvfcError

__all__ = ["ENV", "FLAG", "available_cores", "configure_host_devices", "requested_devices"]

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
