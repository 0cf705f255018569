"""Run configuration: defaults, TOML scenario files, and command-line overrides.

A scenario file can say everything the ``fdi sim`` flags say; flags override it; an
unknown key is an error that names the key, where it was, and the closest valid key.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fdi.agent.agent import AgentParams
from fdi.core.faults import Fault, FaultSpecError, parse_fault
from fdi.core.flocking import FlockParams
from fdi.core.sensing import NoiseParams
from fdi.core.tracking import TrackerParams
from fdi.world.leader import parse_leader
from fdi.world.world import WorldParams


class ScenarioError(ValueError):
    """A scenario or option that cannot be used; the message says what and where."""


@dataclass(frozen=True)
class RunConfig:
    """Everything a run needs. Defaults are the paper's setup (§5): 10 robots, leader on a
    line at 16 m/s, starts uniform in [0, 50]^2, T = 0.01 s; 30 s is long enough to flock
    (~15 s, see ``FlockParams``) and then watch faults play out."""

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

    def __post_init__(self) -> None:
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

    @property
    def ticks(self) -> int:
        return round(self.duration / self.dt)

    def world_params(self) -> WorldParams:
        return WorldParams(
            n=self.n, dt=self.dt, seed=self.seed, leader=self.leader,
            leader_speed=self.leader_speed, init_side=self.init_side, noise=self.noise,
            flock=self.flock, faults=self.faults,
        )

    def agent_params(self) -> AgentParams:
        return AgentParams(flock=self.flock, noise=self.noise, tracker=self.tracker, dt=self.dt)

    def to_dict(self) -> dict[str, Any]:
        """A JSON/TOML-able form that ``from_dict`` reads back to an equal config."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            val = getattr(self, f.name)
            if f.name == "faults":
                out[f.name] = [x.spec for x in val]
            elif dataclasses.is_dataclass(val):
                out[f.name] = dataclasses.asdict(val)
            else:
                out[f.name] = val
        return out


_SECTIONS: dict[str, type] = {"noise": NoiseParams, "flock": FlockParams, "tracker": TrackerParams}
_SCALARS: dict[str, type] = {
    "n": int, "seed": int, "duration": float, "dt": float, "leader": str,
    "leader_speed": float, "init_side": float,
}


def _unknown(key: str, valid: list[str], where: str) -> ScenarioError:
    close = difflib.get_close_matches(key, valid, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ScenarioError(
        f"unknown key {key!r} in {where}{hint}; valid keys: {', '.join(sorted(valid))}"
    )


def _coerce(key: str, val: Any, typ: type, where: str) -> Any:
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
    valid = [*_SCALARS, *_SECTIONS, "faults"]
    kwargs: dict[str, Any] = {}
    for key, val in data.items():
        if key in _SCALARS:
            kwargs[key] = _coerce(key, val, _SCALARS[key], where)
        elif key == "faults":
            kwargs[key] = _parse_faults(val, where)
        elif key in _SECTIONS:
            if not isinstance(val, dict):
                raise ScenarioError(f"{where}: [{key}] must be a table")
            cls = _SECTIONS[key]
            names = {f.name: f for f in dataclasses.fields(cls)}
            sub = {}
            for k2, v2 in val.items():
                if k2 not in names:
                    raise _unknown(k2, list(names), f"{where} [{key}]")
                sub[k2] = _coerce(k2, v2, float, f"{where} [{key}]")
            try:
                kwargs[key] = dataclasses.replace(getattr(base, key), **sub)
            except ValueError as exc:
                raise ScenarioError(f"{where} [{key}]: {exc}") from None
        else:
            raise _unknown(key, valid, where)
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
