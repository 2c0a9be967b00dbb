"""The table of drone drivers ``lfh run NAME`` can start, and their runner.

Each entry maps a name to ``"module:function"``, a ``main(argv) -> int``
with its own argparse parser that shares the bus flags of
:func:`bridge.config.add_bus_arguments`. Modules are imported only when a
driver is started, so a missing optional dependency only matters for the
driver that needs it; :func:`load` then names the extra to install.

>>> sorted(DRIVERS)
['airsim', 'keyboard', 'mavlink', 'mock', 'natnet', 'tello', 'touch']
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Sequence

from drivers.errors import MissingExtra
from lfh_casadi.errors import ValidationError

log = logging.getLogger(__name__)

#: driver name -> "module:main"
DRIVERS: dict[str, str] = {
    "tello": "drivers.vehicles.tello_node:main",
    "mavlink": "drivers.vehicles.mavlink_node:main",
    "touch": "drivers.devices.node:main",
    "keyboard": "drivers.devices.node:main_keyboard",
    "natnet": "drivers.mocap.node:main",
    "airsim": "drivers.vehicles.airsim_node:main",
    "mock": "drivers.vehicles.mock:main",
}

#: driver name -> setup.cfg extra it needs (``pip install -e '.[extra]'``), besides ``bus``
EXTRAS: dict[str, str] = {
    "tello": "bus",
    "mavlink": "mavlink",
    "touch": "bus",
    "keyboard": "bus",
    "natnet": "bus",
    "airsim": "airsim",
    "mock": "bus",
}


def load(name: str) -> Callable[[Sequence[str] | None], int]:
    """Return the ``main(argv)`` of driver ``name``.

    Raises
    ------
    ValidationError
        If ``name`` is not a known driver (the message lists them).
    MissingExtra
        If the driver's optional dependency is not installed.
    """
    if name not in DRIVERS:
        raise ValidationError("driver", f"unknown driver {name!r}; known: {sorted(DRIVERS)} "
                                        f"(extras: {EXTRAS})")
    module_name, func = DRIVERS[name].split(":")
    try:
        module = importlib.import_module(module_name)
    except MissingExtra:
        raise
    except ImportError as exc:
        raise MissingExtra(exc.name or str(exc), EXTRAS.get(name, "bus")) from exc
    return getattr(module, func)


def run(name: str, argv: Sequence[str] | None = None) -> int:
    """Run driver ``name`` with ``argv``; its exit code."""
    return load(name)(argv)
