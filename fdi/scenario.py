"""Run configuration: defaults, TOML scenario files, and command-line overrides.

A scenario file can say everything the ``fdi sim`` flags say; flags override it; an
unknown key is an error that names the key, where it was, and the closest valid key.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fdi.agent.params import AgentParams, FDIParams
from fdi.core.faults import Fault, FaultSpecError, parse_fault
from fdi.core.flocking import FlockParams
from fdi.core.isolation import IsolationParams
from fdi.core.plr import PLRParams
from fdi.core.sensing import NoiseParams
from fdi.core.tracking import TrackerParams
from fdi.netem.channel import LossModel
from fdi.world.leader import parse_leader
from fdi.world.world import WorldParams

SHIPPED_THRESHOLDS = Path(__file__).parent / "data" / "thresholds.json"


class ScenarioError(ValueError):
    """A scenario or option that cannot be used; the message says what and where."""


def load_thresholds(path: str | Path) -> dict[str, dict[str, float]]:
    """A thresholds file (written by ``fdi calibrate``): ``{"thresholds": {evaluation:
    {mode: J_th}}, ...}``."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ScenarioError(f"thresholds file {path} does not exist") from None
    except json.JSONDecodeError as exc:
        raise ScenarioError(f"thresholds file {path} is not valid JSON: {exc}") from None
    table = data.get("thresholds") if isinstance(data, dict) else None
    if not isinstance(table, dict):
        raise ScenarioError(f"thresholds file {path} has no 'thresholds' table")
    out: dict[str, dict[str, float]] = {}
    for ev, modes in table.items():
        if not isinstance(modes, dict):
            raise ScenarioError(f"thresholds file {path}: {ev!r} must map modes to numbers")
        for mode, val in modes.items():
            if mode not in ("packet", "sensor") or isinstance(val, bool) or \
                    not isinstance(val, int | float) or not (val > 0 and math.isfinite(val)):
                raise ScenarioError(f"thresholds file {path}: bad entry {ev}.{mode} = {val!r}")
            out.setdefault(ev, {})[mode] = float(val)
    return out


@dataclass(frozen=True)
class RunConfig:
    """Everything a run needs; the defaults are the paper's setup (paper §5). The 30 s
    leave time for the flock to form (docs/design.md §8.4) and for faults to play out.

    Attributes
    ----------
    n : int
        Number of robots, 10.
    seed : int
        Seed of the start positions, the sensor noise, the ``random`` fault and every
        packet-loss decision (docs/design.md §3.6).
    duration : float
        Length of the run (s), 30.
    dt : float
        Tick T (s), 0.01.
    leader : str
        The virtual leader's path: ``line``, ``circle:RADIUS`` or
        ``zigzag:AMPLITUDE,PERIOD`` (docs/design.md §8.3).
    leader_speed : float
        The leader's speed (m/s), 16.
    init_side : float
        Side of the square [0, init_side]^2 the robots start in, uniformly, at rest (m), 50.
    faults : tuple of Fault
        Actuator faults, ``ROBOT:KIND[=ARGS]@ONSET_S`` (docs/design.md §4.12).
    noise : NoiseParams
        Sensor noise, the ``[noise]`` section.
    flock : FlockParams
        The flocking law (eqs. 4-7), the ``[flock]`` section.
    tracker : TrackerParams
        The relative-state tracker, the ``[tracker]`` section.
    isolation : IsolationParams
        Isolation (eqs. 25-29), the ``[isolation]`` section.
    detection : FDIParams
        Fault detection (eqs. 8-12) and, in ``detection.plr``, PLR estimation
        (eqs. 18-24): the ``[detection]`` and ``[plr]`` sections.
    loss : tuple of str
        Packet-loss schedule of every link, ``MODEL[:ARGS][@START_S]`` entries.
    link_loss : tuple of (str, tuple of str)
        Per-link schedules ``("SRC->DST", entries)`` that replace ``loss`` on that link.
    thresholds : str
        Thresholds file for the J_th left unset in ``detection``; empty: the shipped
        calibration ``fdi/data/thresholds.json`` (docs/design.md §5.3).
    late : float
        Probability in [0, 1) that a robot's command misses its tick, drawn per (robot,
        tick) from the counter-based stream; the actuator then holds its last command
        (``--late P``, docs/design.md §3.7). 0: every command is on time.
    hold_limit_s : float
        The actuator's watchdog (s): a command held longer than this is dropped and the
        robot coasts on zero until a new one arrives (``WorldParams.hold_limit_s``).
    """

    n: int = 10
    seed: int = 0
    duration: float = 30.0
    dt: float = 0.01
    leader: str = "line"
    leader_speed: float = 16.0
    init_side: float = 50.0
    faults: tuple[Fault, ...] = ()
    noise: NoiseParams = field(default_factory=NoiseParams)
    flock: FlockParams = field(default_factory=FlockParams)
    tracker: TrackerParams = field(default_factory=TrackerParams)
    isolation: IsolationParams = field(default_factory=IsolationParams)
    detection: FDIParams = field(default_factory=FDIParams)
    loss: tuple[str, ...] = ()
    link_loss: tuple[tuple[str, tuple[str, ...]], ...] = ()
    thresholds: str = ""
    late: float = 0.0
    hold_limit_s: float = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.late) and 0.0 <= self.late < 1.0):
            raise ScenarioError(f"late must be in [0, 1), got {self.late}")
        if not self.hold_limit_s > 0.0:
            raise ScenarioError(f"hold_limit_s must be > 0 s (inf: no limit), "
                                f"got {self.hold_limit_s}")
        if self.n < 1:
            raise ScenarioError(f"n must be >= 1, got {self.n}")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ScenarioError(f"duration must be > 0 s, got {self.duration}")
        if not (math.isfinite(self.dt) and 0 < self.dt <= 0.1):
            raise ScenarioError(f"dt must be in (0, 0.1] s, got {self.dt}")
        try:
            parse_leader(self.leader, self.leader_speed)
        except ValueError as exc:
            raise ScenarioError(str(exc)) from None
        for f in self.faults:
            if f.robot >= self.n:
                raise ScenarioError(
                    f"fault {f.spec!r} names robot {f.robot}, but the run has robots "
                    f"0..{self.n - 1}"
                )
        try:
            self.loss_model()
        except ValueError as exc:
            raise ScenarioError(str(exc)) from None

    @property
    def ticks(self) -> int:
        return round(self.duration / self.dt)

    def world_params(self) -> WorldParams:
        return WorldParams(
            n=self.n, dt=self.dt, seed=self.seed, leader=self.leader,
            leader_speed=self.leader_speed, init_side=self.init_side, noise=self.noise,
            flock=self.flock, faults=self.faults, late=self.late,
            hold_limit_s=self.hold_limit_s,
        )

    def loss_model(self) -> LossModel:
        """The radio channel: ``loss`` specs for every link, ``link_loss`` overrides; its
        drop decisions are seeded by the run's seed."""
        return LossModel.from_specs(self.loss, {k: list(v) for k, v in self.link_loss},
                                    seed=self.seed)

    def resolved_detection(self) -> FDIParams:
        """``detection`` with every threshold its evaluation uses set: a value given in
        ``[detection]`` wins, else the file ``thresholds`` (the shipped calibration if
        empty). Without FDI, ``detection`` as it is."""
        det = self.detection
        if not det.enabled or det.resolved():
            return det
        source = self.thresholds or SHIPPED_THRESHOLDS
        table = load_thresholds(source)
        filled = {}
        for name, evaluation, mode in det.threshold_sources():
            if det.threshold(name) is not None:
                continue
            val = table.get(evaluation, {}).get(mode)
            if val is None:
                raise ScenarioError(f"no {mode}-mode threshold for evaluation {evaluation!r} "
                                    f"in {source}; run `fdi calibrate`")
            filled[f"threshold_{name}"] = float(val)
        return dataclasses.replace(det, **filled)

    def thresholds_used(self) -> dict[str, float]:
        """J_th by name (``packet``, ``sensor`` and, for ``combined``, ``packet_energy``,
        ``sensor_energy``) as the agents use them."""
        det = self.resolved_detection()
        return {name: float(det.threshold(name)) for name, _, _ in det.threshold_sources()}

    def agent_params(self) -> AgentParams:
        """What every robot's software runs with, thresholds resolved."""
        return AgentParams(flock=self.flock, noise=self.noise, tracker=self.tracker,
                           isolation=self.isolation, fdi=self.resolved_detection(),
                           dt=self.dt)

    def to_dict(self) -> dict[str, Any]:
        """A JSON/TOML-able form that ``from_dict`` reads back to an equal config."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            val = getattr(self, f.name)
            if f.name == "faults":
                out[f.name] = [x.spec for x in val]
            elif f.name == "loss":
                out[f.name] = list(val)
            elif f.name == "link_loss":
                out[f.name] = {k: list(v) for k, v in val}
            elif f.name == "detection":
                out[f.name] = {k: v for k, v in dataclasses.asdict(val).items() if k != "plr"}
                out["plr"] = dataclasses.asdict(val.plr)
            elif dataclasses.is_dataclass(val):
                out[f.name] = dataclasses.asdict(val)
            else:
                out[f.name] = val
        return out


_SECTIONS: dict[str, type] = {
    "noise": NoiseParams, "flock": FlockParams, "tracker": TrackerParams,
    "isolation": IsolationParams, "detection": FDIParams, "plr": PLRParams,
}
_NESTED = {"detection": ("plr",)}  # fields that are sections of their own


def _section_fields(key: str) -> dict[str, Any]:
    """A section's keys and their types (the dataclass's fields, less nested sections)."""
    cls = _SECTIONS[key]
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)
            if f.name not in _NESTED.get(key, ())}


def _section_of(config: RunConfig, key: str) -> Any:
    return config.detection.plr if key == "plr" else getattr(config, key)
_SCALARS: dict[str, type] = {
    "n": int, "seed": int, "duration": float, "dt": float, "leader": str,
    "leader_speed": float, "init_side": float, "thresholds": str, "late": float,
    "hold_limit_s": float,
}


def _unknown(key: str, valid: list[str], where: str) -> ScenarioError:
    close = difflib.get_close_matches(key, valid, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ScenarioError(
        f"unknown key {key!r} in {where}{hint}; valid keys: {', '.join(sorted(valid))}"
    )


def _coerce(key: str, val: Any, typ: Any, where: str) -> Any:
    if typing.get_origin(typ) in (types.UnionType, typing.Union):
        options = typing.get_args(typ)
        if val is None and type(None) in options:
            return None
        typ = next(t for t in options if t is not type(None))
    if typ is bool:
        if not isinstance(val, bool):
            raise ScenarioError(f"{where}: {key} must be true or false, got {val!r}")
        return val
    if typ is int:
        if isinstance(val, bool) or not isinstance(val, int):
            raise ScenarioError(f"{where}: {key} must be an integer, got {val!r}")
        return val
    if typ is float:
        if isinstance(val, bool) or not isinstance(val, int | float):
            raise ScenarioError(f"{where}: {key} must be a number, got {val!r}")
        return float(val)
    if typ is str:
        if not isinstance(val, str):
            raise ScenarioError(f"{where}: {key} must be a string, got {val!r}")
        return val
    return val


def _parse_faults(val: Any, where: str) -> tuple[Fault, ...]:
    if not isinstance(val, list):
        raise ScenarioError(f"{where}: faults must be a list of specs like \"3:stop@0.75\"")
    out = []
    for item in val:
        try:
            if isinstance(item, str):
                out.append(parse_fault(item))
            elif isinstance(item, dict):
                extra = set(item) - {"robot", "kind", "onset_s", "args"}
                if extra:
                    raise _unknown(sorted(extra)[0], ["robot", "kind", "onset_s", "args"],
                                   f"{where} [faults]")
                out.append(Fault(
                    robot=int(item["robot"]), kind=str(item["kind"]),
                    onset_s=float(item["onset_s"]),
                    args=tuple(float(a) for a in item.get("args", ())),
                ))
            else:
                raise ScenarioError(f"{where}: fault {item!r} is neither a spec nor a table")
        except KeyError as exc:
            raise ScenarioError(f"{where}: fault table {item!r} lacks {exc}") from None
        except FaultSpecError as exc:
            raise ScenarioError(f"{where}: {exc}") from None
    return tuple(out)


def config_from_dict(data: dict[str, Any], where: str = "scenario",
                     base: RunConfig | None = None) -> RunConfig:
    """Build a RunConfig from a scenario mapping, on top of ``base`` (defaults)."""
    base = base or RunConfig()
    valid = [*_SCALARS, *_SECTIONS, "faults", "loss", "link_loss"]
    kwargs: dict[str, Any] = {}
    sections: dict[str, Any] = {}
    for key, val in data.items():
        if key in _SCALARS:
            kwargs[key] = _coerce(key, val, _SCALARS[key], where)
        elif key == "faults":
            kwargs[key] = _parse_faults(val, where)
        elif key == "loss":
            if isinstance(val, str):
                val = [val]
            if not (isinstance(val, list) and all(isinstance(x, str) for x in val)):
                raise ScenarioError(f"{where}: loss must be a list of specs like "
                                    f"\"bernoulli:0.5@3\"")
            kwargs[key] = tuple(val)
        elif key == "link_loss":
            if not isinstance(val, dict):
                raise ScenarioError(f"{where}: [link_loss] must be a table of "
                                    f"\"SRC->DST\" = [specs]")
            items = []
            for lk, specs in val.items():
                specs = [specs] if isinstance(specs, str) else specs
                if not (isinstance(specs, list) and all(isinstance(x, str) for x in specs)):
                    raise ScenarioError(f"{where} [link_loss]: {lk} must be a list of specs")
                items.append((str(lk), tuple(specs)))
            kwargs[key] = tuple(items)
        elif key in _SECTIONS:
            if not isinstance(val, dict):
                raise ScenarioError(f"{where}: [{key}] must be a table")
            names = _section_fields(key)
            sub = {}
            for k2, v2 in val.items():
                if k2 not in names:
                    raise _unknown(k2, list(names), f"{where} [{key}]")
                sub[k2] = _coerce(k2, v2, names[k2], f"{where} [{key}]")
            try:
                sections[key] = dataclasses.replace(_section_of(base, key), **sub)
            except ValueError as exc:
                raise ScenarioError(f"{where} [{key}]: {exc}") from None
        else:
            raise _unknown(key, valid, where)
    plr = sections.pop("plr", None)
    kwargs.update(sections)
    if plr is not None:
        kwargs["detection"] = dataclasses.replace(kwargs.get("detection", base.detection),
                                                  plr=plr)
    try:
        return dataclasses.replace(base, **kwargs)
    except ScenarioError:
        raise
    except ValueError as exc:
        raise ScenarioError(f"{where}: {exc}") from None


def load_scenario(path: str | Path, base: RunConfig | None = None) -> RunConfig:
    """Read a TOML scenario file; errors name the file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ScenarioError(f"scenario file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"scenario file {path} is not valid TOML: {exc}") from None
    return config_from_dict(data, where=str(path), base=base)


def apply_overrides(config: RunConfig, **overrides: Any) -> RunConfig:
    """Command-line flags over a config: ``None`` means "not given"."""
    given = {k: v for k, v in overrides.items() if v is not None}
    if "faults" in given:
        given["faults"] = tuple(given["faults"])
    try:
        return dataclasses.replace(config, **given)
    except ScenarioError:
        raise
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
