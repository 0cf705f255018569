"""The loss-spec grammar of the CLI and scenario files: ``MODEL[:ARGS][@START_S]``.

:func:`parse_loss_spec` turns one spec into a link model and its start time,
:func:`parse_loss_specs` several into a :class:`~fdi.netem.models.LossSchedule`,
:func:`parse_link_overrides` the scenario file's ``{"SRC->DST": [specs]}`` table into
per-link schedules. Errors name the spec and print the grammar.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence

from fdi.core.stream import ID_LIMIT
from fdi.netem.models import (
    Bernoulli,
    DistanceLoss,
    GilbertElliott,
    LinkLossModel,
    LossSchedule,
    NoLoss,
)

GRAMMAR = (
    "loss spec grammar: MODEL[:ARGS][@START_S], MODEL one of\n"
    "  none\n"
    "  bernoulli:P\n"
    "  ge:P_GB,P_BG[,LOSS_GOOD,LOSS_BAD]   (Gilbert-Elliott; defaults 0,1)\n"
    "  distance:P0,P1[,EXPONENT[,R]]       (defaults EXPONENT=2, R=8.4 m)\n"
    "probabilities in [0, 1]; START_S = seconds >= 0 when it takes effect (default 0);\n"
    "e.g. bernoulli:0.7@3  ge:0.1,0.3  distance:0,0.5  none@10"
)

_KNOWN = ("none", "bernoulli", "ge", "distance")
_ARITY: dict[str, tuple[int, ...]] = {
    "none": (0,),
    "bernoulli": (1,),
    "ge": (2, 4),
    "distance": (2, 3, 4),
}
_PROB_ARGS: dict[str, tuple[str, ...]] = {
    "bernoulli": ("P",),
    "ge": ("P_GB", "P_BG", "LOSS_GOOD", "LOSS_BAD"),
    "distance": ("P0", "P1"),
}
_ARG_NAMES: dict[str, tuple[str, ...]] = {
    "none": (),
    "bernoulli": ("P",),
    "ge": ("P_GB", "P_BG", "LOSS_GOOD", "LOSS_BAD"),
    "distance": ("P0", "P1", "EXPONENT", "R"),
}


def _spec_error(spec: str, what: str) -> ValueError:
    return ValueError(f"bad loss spec {spec!r}: {what}\n{GRAMMAR}")


def _number(spec: str, label: str, text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise _spec_error(spec, f"{label} = {text.strip()!r} is not a number") from None


def parse_loss_spec(spec: str) -> tuple[float, LinkLossModel]:
    """Parse ``MODEL[:ARGS][@START_S]`` into ``(start_s, model)`` (see :data:`GRAMMAR`).

    Raises ``ValueError`` naming what is wrong (unknown model, wrong number of arguments,
    a probability outside [0, 1], a non-number, a negative start) and restating the
    grammar.
    """
    if not isinstance(spec, str):
        raise _spec_error(repr(spec), "a loss spec must be a string")
    body, at, start_text = spec.strip().partition("@")
    start = 0.0
    if at:
        start = _number(spec, "START_S", start_text)
        if not (0.0 <= start < math.inf):
            raise _spec_error(spec, f"START_S must be a finite time >= 0 s, got {start_text!r}")
    name, colon, arg_text = body.partition(":")
    name = name.strip().lower()
    if not name:
        raise _spec_error(spec, "missing model name")
    if name not in _KNOWN:
        raise _spec_error(spec, f"unknown model {name!r}; known models: {', '.join(_KNOWN)}")
    raw = arg_text.split(",") if colon else []
    if colon and any(not a.strip() for a in raw):
        raise _spec_error(spec, f"empty argument in {arg_text!r}")
    arity = _ARITY[name]
    if len(raw) not in arity:
        want = " or ".join(str(n) for n in arity)
        names = ",".join(_ARG_NAMES[name]) or "no arguments"
        raise _spec_error(
            spec, f"model {name!r} takes {want} argument(s) ({names}), got {len(raw)}"
        )
    labels = _ARG_NAMES[name]
    args = [_number(spec, labels[i], a) for i, a in enumerate(raw)]
    for i, a in enumerate(args):
        if labels[i] in _PROB_ARGS.get(name, ()) and not 0.0 <= a <= 1.0:
            raise _spec_error(
                spec, f"{labels[i]} = {raw[i].strip()} is not a probability in [0, 1]"
            )
    try:
        model: LinkLossModel
        if name == "none":
            model = NoLoss()
        elif name == "bernoulli":
            model = Bernoulli(args[0])
        elif name == "ge":
            model = GilbertElliott(*args)
        else:
            model = DistanceLoss(*args)
    except ValueError as e:
        raise _spec_error(spec, str(e)) from None
    return start, model


def parse_loss_specs(specs: Sequence[str]) -> LossSchedule:
    """Parse several specs (e.g. repeated ``--loss`` options) into a :class:`LossSchedule`."""
    if isinstance(specs, str):
        specs = [specs]
    entries = [parse_loss_spec(s) for s in specs]
    try:
        return LossSchedule(tuple(entries))
    except ValueError as e:
        raise ValueError(f"bad loss schedule {list(specs)!r}: {e}\n{GRAMMAR}") from None


_LINK_RE = re.compile(r"^\s*(\d+)\s*->\s*(\d+)\s*$")


def format_link_key(src: int, dst: int) -> str:
    """``"SRC->DST"``, the scenario-file key for a directed link."""
    return f"{int(src)}->{int(dst)}"


def parse_link_key(key: str) -> tuple[int, int]:
    """Parse a scenario-file link key ``"SRC->DST"`` (e.g. ``"3->4"``) into ``(src, dst)``."""
    m = _LINK_RE.match(key) if isinstance(key, str) else None
    if m is None:
        raise ValueError(
            f"bad link key {key!r}: expected SRC->DST with non-negative integer robot ids, "
            "e.g. '3->4'"
        )
    src, dst = int(m.group(1)), int(m.group(2))
    if src == dst:
        raise ValueError(f"bad link key {key!r}: a link needs two different robots")
    if src >= ID_LIMIT or dst >= ID_LIMIT:
        raise ValueError(f"bad link key {key!r}: robot ids must be below 2**32")
    return src, dst


def parse_link_overrides(
    mapping: Mapping[str, str | Sequence[str]],
) -> dict[tuple[int, int], LossSchedule]:
    """Per-link overrides from the scenario-file form ``{"3->4": ["bernoulli:0.9"]}``.

    A value may be one spec string or a list of them. Errors name the offending key.
    """
    if not isinstance(mapping, Mapping):
        raise ValueError(
            f"link loss overrides must be a mapping 'SRC->DST' -> specs, got {mapping!r}"
        )
    out: dict[tuple[int, int], LossSchedule] = {}
    for key, value in mapping.items():
        link = parse_link_key(key)
        if link in out:
            raise ValueError(f"link {key!r} is given more than once")
        specs = [value] if isinstance(value, str) else value
        if not isinstance(specs, Sequence) or not all(isinstance(s, str) for s in specs):
            raise ValueError(
                f"link {key!r}: expected a loss spec string or a list of them, got {value!r}"
            )
        try:
            out[link] = parse_loss_specs(list(specs))
        except ValueError as e:
            raise ValueError(f"link {key!r}: {e}") from None
    return out
