"""Named simulation scenarios, read from the package data file ``scenarios.json``.

A scenario is the file's ``defaults`` deep-merged with the scenario's own entries; a
scenario may only override keys that the defaults define (plus ``seed`` and the
``balance.transducers_gain_error`` shortcut). Every scenario carries a seed: the same
scenario and seed give the same recording bit for bit. ``docs/plant.md`` documents each.
"""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

from hhcctl.errors import InputError
from hhcctl.hil.balance import Transducer
from hhcctl.hil.disturbances import (Disturbances, Noise, Pickup, Quantisation,
                                     Recirculation, Spikes, SpeedJitter)
from hhcctl.hil.rotor import Dissimilarity, FlightCondition, RotorParameters

__all__ = ["Scenario", "Trim", "BalanceSetup", "Actuators", "load_scenario",
           "scenario_names", "scenario_from_dict"]


@dataclass(frozen=True)
class Trim:
    """Trim targets.

    ``frame = "hub"``: mean Fz = ``thrust_N`` with collective only (cyclic held at 0).
    ``frame = "wind"``: lift ``thrust_N``, propulsive force ``propulsive_N`` (forward +)
    and side force ``side_N`` (toward psi = 90 deg +) in wind-tunnel axes, reached with
    collective and both cyclics.
    """

    frame: str = "hub"
    thrust_N: float = 1500.0
    propulsive_N: float = 0.0
    side_N: float = 0.0


@dataclass(frozen=True)
class BalanceSetup:
    """Balance transducers, hub height, measured pitch channels and range headroom.

    ``authority_deg``: the offset / HHC amplitude the channel ranges must record without
    clipping. ``mode_hz``: frequency of the stand's structural mode (0: a rigid stand),
    ``mode_damping`` its damping ratio; ``vertical_mode_hz`` / ``vertical_damping`` (Fz) and
    ``rocking_mode_hz`` / ``rocking_damping`` (Fx, Fy, Mx, My) set the stand's separate
    vertical and rocking modes (None: the common mode's values; :mod:`hhcctl.hil.balance`).
    """

    transducers: tuple
    hub_height_m: float
    pitch_blades: tuple = (1,)
    headroom: float = 3.0
    authority_deg: float = 0.3
    mode_hz: float = 0.0
    mode_damping: float = 0.05
    vertical_mode_hz: float | None = None
    vertical_damping: float | None = None
    rocking_mode_hz: float | None = None
    rocking_damping: float | None = None


@dataclass(frozen=True)
class Actuators:
    """Slew limits of the primary (electric) and dynamic (hydraulic) META actuators, deg/s."""

    primary_slew_deg_per_s: float = 1.0
    dynamic_slew_deg_per_s: float = 2.0


@dataclass(frozen=True)
class Scenario:
    """One named operating point of the simulated rig (all parts frozen)."""

    name: str
    description: str
    seed: int
    samples_per_rev: int
    start_utc: str
    test_point: str
    speed_tolerance: float
    rotor: RotorParameters
    condition: FlightCondition
    trim: Trim
    dissimilarity: Dissimilarity
    balance: BalanceSetup
    actuators: Actuators
    disturbances: Disturbances


@lru_cache(maxsize=1)
def _data() -> dict:
    text = resources.files("hhcctl.hil").joinpath("scenarios.json").read_text(encoding="utf-8")
    return json.loads(text)


def scenario_names() -> list[str]:
    """Names of the scenarios in the package data file, in file order."""
    return list(_data()["scenarios"])


def _merge(base: dict, over: dict, where: str) -> dict:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if key not in base:
            raise InputError(f"scenario: unknown key {where}{key!r}")
        if isinstance(base[key], dict) and base[key] and isinstance(value, dict):
            out[key] = _merge(base[key], value, f"{where}{key}.")
        else:
            out[key] = copy.deepcopy(value)
    return out


def _build(cls, d: dict, where: str):
    try:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
    except TypeError as exc:
        raise InputError(f"scenario {where}: {exc}") from None


def scenario_from_dict(name: str, entry: dict, defaults: dict | None = None) -> Scenario:
    """Build a Scenario from a scenario entry merged over ``defaults``.

    Raises
    ------
    InputError
        For an unknown key or a wrong value.
    """
    defaults = _data()["defaults"] if defaults is None else defaults
    entry = dict(entry)
    if "seed" not in entry:
        raise InputError(f"scenario {name}: seed missing")
    seed = entry.pop("seed")
    if not isinstance(seed, int) or seed < 0:
        raise InputError(f"scenario {name}: seed must be a non-negative integer")
    bal = dict(entry.pop("balance", {}))
    gains = bal.pop("transducers_gain_error", None)
    d = _merge(defaults, entry, "")
    d["balance"] = _merge(defaults["balance"], bal, "balance.")
    trans = [dict(t) for t in d["balance"]["transducers"]]
    if gains is not None:
        if len(gains) > len(trans):
            raise InputError(f"scenario {name}: more gain errors than transducers")
        for t, g in zip(trans, gains):
            t["gain_error"] = float(g)
    dist = d["disturbances"]
    disturbances = Disturbances(
        noise=Noise(std=dict(dist["noise"]["std"])),
        recirculation=_build(Recirculation, dist["recirculation"], "recirculation"),
        pickup=Pickup(frequency_hz=float(dist["pickup"]["frequency_hz"]),
                      amplitude=dict(dist["pickup"]["amplitude"])),
        quantisation=_build(Quantisation, dist["quantisation"], "quantisation"),
        speed_jitter=_build(SpeedJitter, dist["speed_jitter"], "speed_jitter"),
        spikes=_build(Spikes, dist["spikes"], "spikes"),
    )
    rotor = _build(RotorParameters, d["rotor"], "rotor")
    trim = _build(Trim, d["trim"], "trim")
    if trim.frame not in ("hub", "wind"):
        raise InputError(f"scenario {name}: trim.frame must be 'hub' or 'wind'")
    bits = disturbances.quantisation.adc_bits
    if not 1 <= bits <= 16:
        raise InputError(f"scenario {name}: adc_bits must be 1..16")
    return Scenario(
        name=name, description=d["description"], seed=seed,
        samples_per_rev=int(d["samples_per_rev"]), start_utc=d["start_utc"],
        test_point=d["test_point"], speed_tolerance=float(d["speed_tolerance"]),
        rotor=rotor, condition=_build(FlightCondition, d["condition"], "condition"),
        trim=trim, dissimilarity=_build(Dissimilarity, d["dissimilarity"], "dissimilarity"),
        balance=BalanceSetup(
            transducers=tuple(_build(Transducer, t, "transducer") for t in trans),
            hub_height_m=float(d["balance"]["hub_height_m"]),
            pitch_blades=tuple(d["balance"]["pitch_blades"]),
            headroom=float(d["balance"]["headroom"]),
            authority_deg=float(d["balance"]["authority_deg"]),
            mode_hz=float(d["balance"]["mode_hz"]),
            mode_damping=float(d["balance"]["mode_damping"]),
            **{k: _optional_float(d["balance"], k, name) for k in (
                "vertical_mode_hz", "vertical_damping", "rocking_mode_hz", "rocking_damping")}),
        actuators=_build(Actuators, d["actuators"], "actuators"),
        disturbances=disturbances,
    )


def _optional_float(section: dict, key: str, name: str) -> float | None:
    """A number or null/absent (None) from a scenario section."""
    v = section.get(key)
    if v is None:
        return None
    try:
        return float(v)
    except (TypeError, ValueError):
        raise InputError(f"scenario {name}: balance.{key} must be a number or null, got {v!r}") from None


def load_scenario(name: str) -> Scenario:
    """The named scenario.

    Raises
    ------
    InputError
        For an unknown name; the message lists the known scenarios.
    """
    scenarios = _data()["scenarios"]
    if name not in scenarios:
        raise InputError(f"unknown scenario {name!r}; known scenarios: "
                         + ", ".join(scenarios))
    return scenario_from_dict(name, scenarios[name])
