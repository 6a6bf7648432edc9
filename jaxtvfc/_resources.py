"""Where the shipped scenario files are, in a wheel and in a checkout.

The repository keeps its scenario specs in the top-level ``sweeps/`` folder (data only:
``sweeps/examples/*.toml``, ``sweeps/paper/*.toml``). The wheel ships the same files as package
data under ``jaxtvfc/data/`` (``[tool.setuptools] package-dir`` maps ``jaxtvfc.data`` to
``sweeps``). An editable install imports ``jaxtvfc`` from the checkout itself, where there is no
``jaxtvfc/data/``; the files are then the checkout's ``sweeps/``. :func:`sweeps_dir` looks in
exactly these two places, in this order, and raises if neither holds the files.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

_CHECKOUT_SWEEPS = Path(__file__).resolve().parent.parent / "sweeps"


def sweeps_dir() -> Path:
    """The folder holding ``examples/`` and ``paper/`` scenario files.

    Returns:
        ``<site-packages>/jaxtvfc/data`` for an installed wheel, ``<checkout>/sweeps`` for an
        editable install or a checkout.

    Raises:
        FileNotFoundError: neither location exists (a broken installation).
    """
    packaged = resources.files("jaxtvfc") / "data"
    if packaged.is_dir():
        return Path(str(packaged))  # a plain directory: jaxtvfc is never imported from a zip
    if _CHECKOUT_SWEEPS.is_dir():
        return _CHECKOUT_SWEEPS
    raise FileNotFoundError(
        f"jaxtvfc's scenario files are missing: neither {packaged} (wheel) nor "
        f"{_CHECKOUT_SWEEPS} (checkout) exists; reinstall jaxtvfc"
    )


def scenario_file(name: str) -> Path:
    """A shipped scenario file by its path relative to :func:`sweeps_dir`.

    Args:
        name: e.g. ``"examples/demo.toml"`` or ``"paper/sim_fig3a_no_attack.toml"``.

    Returns:
        The file's path on disk.

    Raises:
        FileNotFoundError: no such shipped file.
    """
    path = sweeps_dir() / name
    if not path.is_file():
        raise FileNotFoundError(f"no shipped scenario file {name!r} in {path.parent}")
    return path
