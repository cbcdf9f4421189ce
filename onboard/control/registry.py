"""Controller registry: ``onboard --controller NAME`` and the CTRL_TYPE parameter.

Each entry maps a name to (CTRL_TYPE integer, factory); ``GAINS[name]`` is the class of
its gains dataclass. A factory takes the nominal vehicle parameters
(sitl.qball.QballParams is the shared parameter record) and an optional dict of
dotted-path gain overrides (onboard/control/gains.py), and returns a ``Controller``.
"""

from __future__ import annotations

from typing import Callable

from onboard.control.base import Controller

Factory = Callable[..., Controller]
CONTROLLERS: dict[str, tuple[int, Factory]] = {}
GAINS: dict[str, type] = {}

# parameter-name prefix of each controller's gains (onboard/parameters.py)
PREFIX = {"baseline": "BL", "alqt": "AQT", "ppb_indirect": "PBI", "ppb_direct": "PBD",
          "benchmark2": "BM2", "benchmark3": "BM3", "alqc": "AQC", "amc": "AMC"}


def register(name: str, ctrl_type: int, factory: Factory, gains: type) -> None:
    if name in CONTROLLERS or any(t == ctrl_type for t, _ in CONTROLLERS.values()):
        raise ValueError(f"controller {name!r} / CTRL_TYPE {ctrl_type} registered twice")
    CONTROLLERS[name] = (ctrl_type, factory)
    GAINS[name] = gains


def names() -> list[str]:
    _load()
    return sorted(CONTROLLERS, key=lambda n: CONTROLLERS[n][0])


def create(name: str, **kw) -> Controller:
    _load()
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(names())}")
    return CONTROLLERS[name][1](**kw)


def by_type(ctrl_type: int) -> str:
    _load()
    for n, (t, _) in CONTROLLERS.items():
        if t == ctrl_type:
            return n
    raise ValueError(f"unknown CTRL_TYPE {ctrl_type}")


_loaded = False


def _load() -> None:
    """Import the controller modules (each registers itself)."""
    global _loaded
    if _loaded:
        return
    _loaded = True
    import onboard.control.baseline  # noqa: F401               # baseline 1 (benchmark 1)
    import onboard.control.alqt  # noqa: F401                   # alqt 2
    import onboard.control.adaptive_attitude  # noqa: F401      # ppb_indirect 3, ppb_direct 4, benchmark2 5, benchmark3 6
    import onboard.control.alqc  # noqa: F401                   # alqc 7
    import onboard.control.amc  # noqa: F401                    # amc 8
