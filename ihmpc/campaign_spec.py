"""Campaign specifications: scenarios × seeds × perturbation distributions (docs/campaign.md).

A spec is a TOML file (``configs/campaigns/example.toml``; a shipped one is found by name)::

    name = "example"
    seed = 16                          # the campaign seed
    flights = 200                      # N (``ihmpc campaign --flights`` overrides it)
    scenarios = ["hover", "setpoint_shift", "gust"]

    [perturbation]                     # the keys of sitl/perturbation.py's [perturbation]
    mass_scale = { uniform = [0.8, 1.2] }
    servo_offset_rad = { normal = [0.0, 0.005], clip = [-0.0175, 0.0175] }
    sensor_noise_scale = 2.0           # a fixed value

It is validated as strictly as every configuration of the project (:mod:`configs.schema`'s
checkers): unknown keys are refused naming them, a distribution must fit its key's range (a
uniform range whose low end is above its high one, a negative standard deviation, a mass scale
that can reach 0, NaN: refused), and every error reads ``file: key: what is wrong``.

Flight ``i`` flies ``scenarios[i % len(scenarios)]``; its sensor noise seed and every drawn
value come from its own random stream, ``SeedSequence(seed, spawn_key=(i, crc32(key)))``, so a
flight's draw depends on the campaign seed and its index alone — not on the worker count, the
order flights finish in, nor on which other keys the spec perturbs (:func:`draw`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from configs import files
from configs.schema import ConfigError, FieldError, boolean, from_table, integer, number, string

if TYPE_CHECKING:
    from sitl.perturbation import Perturbation

logger = logging.getLogger(__name__)

__all__ = [
    "CampaignSpec",
    "Distribution",
    "FlightDraw",
    "SpecError",
    "draw",
    "load_spec",
    "parse_spec",
    "resolve_spec_path",
]

CAMPAIGNS_FOLDER = "campaigns"
NORMAL_REACH_SIGMA = 6.0
"""An unclipped normal distribution must keep its key's range this many σ about its mean."""
NOISE_SEED_KEY = "noise_seed"


class SpecError(ConfigError):
    """A campaign specification is missing a value or has a wrong one."""


@dataclass(frozen=True)
class Distribution:
    """How one perturbation key is drawn for each flight.

    Attributes
    ----------
    kind : str
        ``"fixed"`` (``value``), ``"uniform"`` (``low``, ``high``) or ``"normal"`` (``mean``,
        ``std``, clipped to ``clip`` if given).
    value : float or tuple of float or None
        A fixed value, as the key takes it (a per-actuator key: one value or one per actuator).
    low, high, mean, std : float
        The parameters, in the key's unit.
    clip : tuple of 2 float or None
        Normal draws are clipped to ``[clip[0], clip[1]]``.
    shared : bool
        A key with several values (an axis or an actuator each): one draw for all of them
        (default: each drawn on its own).
    """

    kind: str
    value: float | tuple[float, ...] | None = None
    low: float = math.nan
    high: float = math.nan
    mean: float = math.nan
    std: float = math.nan
    clip: tuple[float, float] | None = None
    shared: bool = False

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray[Any, np.dtype[np.float64]]:
        """``size`` draws (one, repeated, if ``shared``)."""
        n = 1 if self.shared else size
        if self.kind == "uniform":
            out = rng.uniform(self.low, self.high, n)
        else:
            out = rng.normal(self.mean, self.std, n)
            if self.clip is not None:
                out = np.clip(out, *self.clip)
        return np.broadcast_to(out, (size,)).astype(np.float64)

    def to_json(self) -> dict[str, Any]:
        """The distribution's parameters (for the campaign's record and its hash)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if _given(v)}


def _given(v: Any) -> bool:
    return v is not None and not (isinstance(v, float) and math.isnan(v))


@dataclass(frozen=True)
class CampaignSpec:
    """A validated campaign specification (module docstring; docs/campaign.md).

    Attributes
    ----------
    path : Path
        The spec file.
    name, description : str
        Its name (default: the file's stem) and what it is for.
    seed : int
        The campaign seed.
    flights : int
        N, the number of flights.
    scenarios : tuple of str
        What ``ihmpc fly --scenario`` takes: names, or scenario files as absolute paths
        (a relative one is taken from the spec's folder).
    duration_s : float or None
        Every flight's scenario time, s (None: each scenario's own).
    config : Path
        The vehicle and daemon file flown (default: the shipped ``flying_platform.toml``).
    output : str
        The daemon's output, ``"mavlink"`` or ``"can"``.
    noise_seed : int or None
        Every flight's SITL noise seed (None: drawn per flight).
    distributions : dict of str to Distribution
        The perturbation keys drawn or fixed, in :class:`sitl.perturbation.Perturbation`'s
        order; a key not listed keeps its identity value.
    n_motors, n_servos : int
        The vehicle's actuators (the sizes of the per-actuator draws).
    vehicle : str
        The vehicle, for messages (``"the Flying Platform"``, ``"a multirotor"``).
    """

    path: Path
    name: str
    description: str
    seed: int
    flights: int
    scenarios: tuple[str, ...]
    duration_s: float | None
    config: Path
    output: str
    noise_seed: int | None
    distributions: dict[str, Distribution]
    n_motors: int
    n_servos: int
    vehicle: str

    def digest(self) -> str:
        """A hash of everything a flight's draw and flight depend on (all but ``flights``):
        an output folder made with another spec is refused rather than resumed."""
        record = {
            "seed": self.seed,
            "scenarios": list(self.scenarios),
            "duration_s": self.duration_s,
            "config": str(self.config),
            "config_sha256": hashlib.sha256(self.config.read_bytes()).hexdigest(),
            "output": self.output,
            "noise_seed": self.noise_seed,
            "distributions": {k: d.to_json() for k, d in self.distributions.items()},
        }
        return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()

    def size(self, key: str) -> int:
        """How many values the perturbation key ``key`` holds for this vehicle: one per
        actuator, else as many as its default (``sitl.perturbation.Perturbation``)."""
        from sitl.perturbation import PER_ACTUATOR_KEYS, actuator_count

        if key in PER_ACTUATOR_KEYS:
            return actuator_count(key, self.n_motors, self.n_servos)
        default = _default(key)
        return len(default) if isinstance(default, tuple) else 1


@dataclass(frozen=True)
class FlightDraw:
    """What flight ``index`` of a campaign flies.

    Attributes
    ----------
    index : int
        The flight's index, 0 … N − 1.
    scenario : str
        The scenario (``ihmpc fly --scenario``).
    noise_seed : int
        The SITL's noise seed (``ihmpc fly --seed``).
    perturbation : Perturbation
        The drawn perturbation, per-actuator keys in full.
    """

    index: int
    scenario: str
    noise_seed: int
    perturbation: Perturbation


def _stream(seed: int, index: int, key: str) -> np.random.Generator:
    """Flight ``index``'s own random stream for ``key``."""
    return np.random.default_rng(
        np.random.SeedSequence(seed, spawn_key=(index, zlib.crc32(key.encode())))
    )


def draw(spec: CampaignSpec, index: int) -> FlightDraw:
    """Flight ``index``'s scenario, noise seed and perturbation (module docstring)."""
    from sitl.perturbation import Perturbation

    if not 0 <= index < spec.flights:
        raise SpecError(f"{spec.path}: flight {index}: not in 0 … {spec.flights - 1}")
    noise_seed = spec.noise_seed
    if noise_seed is None:
        noise_seed = int(_stream(spec.seed, index, NOISE_SEED_KEY).integers(0, 2**31 - 1))
    values: dict[str, Any] = {}
    for key, dist in spec.distributions.items():
        if dist.kind == "fixed":
            values[key] = dist.value
            continue
        x = dist.sample(_stream(spec.seed, index, key), spec.size(key))
        scalar = not isinstance(_default(key), tuple)
        values[key] = float(x[0]) if scalar else tuple(float(v) for v in x)
    perturbation = dataclasses.replace(Perturbation(), **values)
    return FlightDraw(
        index=index,
        scenario=spec.scenarios[index % len(spec.scenarios)],
        noise_seed=noise_seed,
        perturbation=perturbation.for_actuators(spec.n_motors, spec.n_servos, vehicle=spec.vehicle),
    )


def _default(key: str) -> Any:
    """The identity perturbation's value of ``key``."""
    from sitl.perturbation import Perturbation

    return getattr(Perturbation(), key)


# ------------------------------------------------------------------------------ parsing
_TOP_KEYS = {
    "name": string,
    "description": string,
    "seed": integer(0, 2**63 - 1),
    "flights": integer(1, 1_000_000),
    "scenarios": None,  # checked below: a non-empty list of scenario names or files
    "duration_s": number(0.0, 3600.0, open_lo=True),
    "config": string,
    "output": None,
    "noise_seed": None,
}
_DIST_KEYS = ("uniform", "normal", "clip", "shared")


def _fail(where: str, key: str, what: str) -> SpecError:
    return SpecError(f"{where}: {key}: {what}")


def _pair(where: str, key: str, raw: Any) -> tuple[float, float]:
    check = number()
    if not isinstance(raw, list | tuple) or len(raw) != 2:
        raise _fail(where, key, f"expected a list of 2 numbers, got {raw!r}")
    try:
        a, b = check(raw[0]), check(raw[1])
    except ValueError as exc:
        raise _fail(where, key, str(exc)) from None
    return a, b


def _key_accepts(key: str, x: float) -> str | None:
    """What is wrong with ``x`` as every value of perturbation key ``key`` (None: nothing)."""
    from sitl.perturbation import Perturbation

    f = {f.name: f for f in dataclasses.fields(Perturbation)}[key]
    value: Any = [x, x, x] if key in ("inertia_scale", "com_offset_m") else x
    try:
        f.metadata["check"](value)
    except ValueError as exc:
        return str(exc)
    return None


def _distribution(where: str, key: str, raw: Any, *, vector: bool) -> Distribution:
    """One ``[perturbation]`` entry: a fixed value, or a table with ``uniform`` or ``normal``."""
    from sitl.perturbation import Perturbation, PerturbationError

    label = f"perturbation.{key}"
    if not isinstance(raw, Mapping):  # a fixed value, checked as the SITL checks it
        try:
            fixed = from_table(
                Perturbation, {key: raw}, source=where, table_name="perturbation",
                error=PerturbationError,
            )  # fmt: skip
        except PerturbationError as exc:
            raise SpecError(str(exc)) from None
        return Distribution("fixed", value=getattr(fixed, key))
    for name in raw:
        if name not in _DIST_KEYS:
            raise _fail(where, f"{label}.{name}", f"unknown key (known: {', '.join(_DIST_KEYS)})")
    kinds = [k for k in ("uniform", "normal") if k in raw]
    if len(kinds) != 1:
        raise _fail(where, label, "expected exactly one of uniform = [low, high] or normal ="
                    f" [mean, std] (or a fixed value), got {dict(raw)!r}")  # fmt: skip
    kind = kinds[0]
    shared = False
    if "shared" in raw:
        try:
            shared = boolean(raw["shared"])
        except ValueError as exc:
            raise _fail(where, f"{label}.shared", str(exc)) from None
        if not vector:
            raise _fail(where, f"{label}.shared", "only for a key with several values")

    def in_range(name: str, x: float) -> None:
        what = _key_accepts(key, x)
        if what is not None:
            raise _fail(where, f"{label}.{name}", f"{x!r} is outside {key}'s range: {what}")

    if kind == "uniform":
        if "clip" in raw:
            raise _fail(where, f"{label}.clip", "only for a normal distribution")
        low, high = _pair(where, f"{label}.uniform", raw["uniform"])
        if low > high:
            raise _fail(where, f"{label}.uniform", f"low {low!r} > high {high!r}")
        in_range("uniform", low)
        in_range("uniform", high)
        return Distribution("uniform", low=low, high=high, shared=shared)
    mean, std = _pair(where, f"{label}.normal", raw["normal"])
    if std < 0.0:
        raise _fail(where, f"{label}.normal", f"std must be >= 0, got {std!r}")
    in_range("normal", mean)
    clip = None
    if "clip" in raw:
        clip = _pair(where, f"{label}.clip", raw["clip"])
        if clip[0] > clip[1]:
            raise _fail(where, f"{label}.clip", f"low {clip[0]!r} > high {clip[1]!r}")
        in_range("clip", clip[0])
        in_range("clip", clip[1])
    else:
        for x in (mean - NORMAL_REACH_SIGMA * std, mean + NORMAL_REACH_SIGMA * std):
            if _key_accepts(key, x) is not None:
                raise _fail(
                    where, f"{label}.normal",
                    f"mean ± {NORMAL_REACH_SIGMA:g} σ reaches {x:g}, outside {key}'s range"
                    " (add clip = [low, high])",
                )  # fmt: skip
    return Distribution("normal", mean=mean, std=std, clip=clip, shared=shared)


def _scenarios(where: str, raw: Any, folder: Path) -> tuple[str, ...]:
    from sitl.scenario_file import ScenarioError, is_scenario_file, resolve_scenario
    from sitl.scenarios import SCENARIOS

    if not isinstance(raw, list) or not raw or not all(isinstance(s, str) for s in raw):
        raise _fail(where, "scenarios", f"expected a non-empty list of scenario names, got {raw!r}")
    out = []
    for i, name in enumerate(raw):
        spec = name
        if name not in SCENARIOS and is_scenario_file(name):
            spec = str((folder / name).resolve())  # a file: from the spec's folder
        try:
            resolve_scenario(spec)
        except ScenarioError as exc:
            raise _fail(where, f"scenarios[{i}]", str(exc)) from None
        out.append(spec)
    return tuple(out)


def parse_spec(document: Mapping[str, Any], path: Path) -> CampaignSpec:
    """Validate a spec document read from ``path`` (module docstring).

    Raises
    ------
    SpecError
        ``file: key: what is wrong``.
    """
    from configs.vehicle import build_model, load_vehicle_params
    from sitl.config import ActuatorConfig
    from sitl.perturbation import TABLE, Perturbation
    from sitl.vehicle import sim_vehicle

    where = str(path)
    folder = path.resolve().parent
    values: dict[str, Any] = {}
    for key, raw in document.items():
        if key == TABLE:
            continue
        if key not in _TOP_KEYS:
            known = ", ".join(sorted([*_TOP_KEYS, TABLE]))
            raise _fail(where, key, f"unknown key (known: {known})")
        check = _TOP_KEYS[key]
        if check is None:
            continue
        try:
            values[key] = check(raw)
        except ValueError as exc:
            raise _fail(where, key, str(exc)) from None
    for key in ("seed", "flights", "scenarios"):
        if key not in document:
            raise _fail(where, key, "missing (required)")
    output = document.get("output", "mavlink")
    if output not in ("mavlink", "can"):
        raise _fail(where, "output", f"expected 'mavlink' or 'can', got {output!r}")
    noise_seed = document.get("noise_seed", "drawn")
    if noise_seed != "drawn":
        try:
            noise_seed = integer(0, 2**31 - 1)(noise_seed)
        except ValueError:
            raise _fail(
                where, "noise_seed", f'expected "drawn" or an integer >= 0, got {noise_seed!r}'
            ) from None
    config = files.vehicle_config_path()
    if "config" in values:
        config = (folder / values["config"]).resolve()
    try:
        model = build_model(load_vehicle_params(config))
    except (ConfigError, OSError) as exc:
        raise _fail(where, "config", str(exc)) from None
    vehicle = sim_vehicle(model, ActuatorConfig())
    table = document.get(TABLE, {})
    if not isinstance(table, Mapping):
        raise _fail(where, TABLE, f"expected a table, got {table!r}")
    order = [f.name for f in dataclasses.fields(Perturbation)]
    for key in table:
        if key not in order:
            raise _fail(where, f"{TABLE}.{key}", f"unknown key (known: {', '.join(sorted(order))})")
    distributions = {
        key: _distribution(
            where, key, table[key], vector=isinstance(getattr(Perturbation(), key), tuple)
        )
        for key in order
        if key in table
    }
    if vehicle.layout.n_servos == 0:
        for key, dist in distributions.items():
            if key.startswith("servo_") and dist.kind != "fixed":
                raise _fail(
                    where, f"{TABLE}.{key}",
                    "a multirotor has no servos (only the Flying Platform's flaps can be offset"
                    " or lagged)",
                )  # fmt: skip
    spec = CampaignSpec(
        path=path,
        name=values.get("name", path.stem),
        description=values.get("description", ""),
        seed=values["seed"],
        flights=values["flights"],
        scenarios=_scenarios(where, document["scenarios"], folder),
        duration_s=values.get("duration_s"),
        config=config,
        output=output,
        noise_seed=None if noise_seed == "drawn" else noise_seed,
        distributions=distributions,
        n_motors=vehicle.layout.n_motors,
        n_servos=vehicle.layout.n_servos,
        vehicle="the Flying Platform" if vehicle.kind == "flying_platform" else "a multirotor",
    )
    try:  # the fixed values and the ranges' ends against this vehicle (its actuator counts)
        draw(spec, 0)
    except FieldError as exc:
        raise _fail(where, f"{TABLE}.{exc.key}", exc.what) from None
    return spec


def resolve_spec_path(spec: str) -> Path:
    """``ihmpc campaign SPEC``: a file, or the name of one shipped in ``configs/campaigns/``.

    Raises
    ------
    SpecError
        Neither a file nor a shipped campaign.
    """
    if spec.endswith(".toml") or os.path.exists(spec):
        return Path(spec)
    shipped = files.package_file(f"{CAMPAIGNS_FOLDER}/{spec}.toml")
    if shipped.is_file():
        return shipped
    raise SpecError(f"{spec}: no such campaign file (nor a shipped campaign of that name)")


def load_spec(spec: str) -> CampaignSpec:
    """Read and validate a campaign spec (a path, or a shipped campaign's name)."""
    path = resolve_spec_path(spec)
    return parse_spec(files.read_toml(path, error=SpecError), path)
