"""Bridges between the wire's messages and the core's classes (``Observation``,
``Packets``, ``LinkDiag``), and the run configuration the world serves on ``ctl/config``."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from fdi.core.control import Table
from fdi.core.links import LinkDiag
from fdi.core.packets import ROBOT_ID_LIMIT, Packets
from fdi.core.sensing import Observation
from fdi.wire import codec
from fdi.wire.codec import CtlMsg, DiagMsg, SenseMsg, TxBatch, TxMsg, encode, encode_ctl
from fdi.wire.errors import J_INVALID, MAX_HOPS, MAX_INFO, MAX_STR, SCHEMA_VERSION, WireError

# ------------------------------------------------- bridges to the core's classes


def observation_to_sense(obs: Observation, i: int, rx_tick: int | None = None) -> bytes:
    """The ``sense/<i>`` payload: robot ``i``'s part of ``obs``."""
    return observation_to_senses(obs.for_robots([i]), rx_tick)[0]


def observation_to_senses(obs: Observation, rx_tick: int | None = None) -> list[bytes]:
    """Every robot's ``sense`` payload, in the order of ``obs.robots``, with the readings
    split in one pass (the world's tick)."""
    lo = np.searchsorted(obs.observer, obs.robots, side="left")
    hi = np.searchsorted(obs.observer, obs.robots, side="right")
    applied = obs.applied_ticks()
    out = []
    for q, i in enumerate(obs.robots.tolist()):
        a, b = lo[q], hi[q]
        out.append(encode(SenseMsg(i, obs.tick, obs.t, obs.own_p[q], obs.own_v[q],
                                   obs.target[a:b], obs.range_m[a:b], obs.bearing_rad[a:b],
                                   obs.leader_p, obs.leader_v, rx_tick, int(applied[q])),
                          check=False))
    return out


def sense_to_observation(msg: SenseMsg) -> Observation:
    """The one-robot Observation of a decoded sense message (core dtypes)."""
    m = msg.target.size
    return Observation(
        tick=msg.tick,
        t=msg.t,
        robots=np.array([msg.robot], dtype=np.intp),
        own_p=np.asarray(msg.own_p, dtype=np.float64).reshape(1, 2),
        own_v=np.asarray(msg.own_v, dtype=np.float64).reshape(1, 2),
        observer=np.full(m, msg.robot, dtype=np.intp),
        target=np.asarray(msg.target, dtype=np.intp),
        range_m=np.asarray(msg.range_m, dtype=np.float64),
        bearing_rad=np.asarray(msg.bearing_rad, dtype=np.float64),
        leader_p=np.asarray(msg.leader_p, dtype=np.float64),
        leader_v=np.asarray(msg.leader_v, dtype=np.float64),
        applied=np.array([msg.tick - 1 if msg.applied is None else msg.applied],
                         dtype=np.int64),
    )


def fast_sense_observation(payload: bytes, robot: int, n_robots: int | None
                           ) -> tuple[Observation, int | None] | None:
    """``(sense_to_observation(msg), msg.rx_tick)`` of a ``sense/<robot>`` payload, read
    by the compiled fast path (``fdi.wire._fast.sense_raw``) from the bytes themselves;
    None where it declines (or is not built): then :func:`decode_sample`, the reference,
    decodes the payload and gives the same, or the reason it is rejected."""
    if not codec.fast_readable(payload):
        return None
    raw = codec._fast.sense_raw(payload, robot,
                                ROBOT_ID_LIMIT if n_robots is None else n_robots,
                                SCHEMA_VERSION)
    if raw is None:
        return None
    tick, t, rx_tick, applied, floats, target = raw
    f = np.frombuffer(floats, dtype=np.float64)
    m = (f.size - 8) // 2
    own = f[:4].reshape(2, 1, 2)
    return Observation(
        tick=tick, t=t, robots=np.array([robot], dtype=np.intp), own_p=own[0], own_v=own[1],
        observer=np.full(m, robot, dtype=np.intp), target=np.frombuffer(target, dtype=np.intp),
        range_m=f[8:8 + m], bearing_rad=f[8 + m:], leader_p=f[4:6], leader_v=f[6:8],
        applied=np.array([tick - 1 if applied is None else applied], dtype=np.int64),
    ), rx_tick


def fast_rx_packets(payload: bytes, dst: int, n_robots: int | None
                    ) -> tuple[int, Packets] | None:
    """``(msg.tick, tx_to_packets(msg.packets))`` of an ``rx/<dst>`` payload of one or
    more packets, read by the compiled fast path (``fdi.wire._fast.rx_raw``) from the
    bytes themselves; None where it declines (or is not built), as
    :func:`fast_sense_observation`."""
    if not codec.fast_readable(payload):
        return None
    raw = codec._fast.rx_raw(payload, dst, ROBOT_ID_LIMIT if n_robots is None else n_robots,
                             SCHEMA_VERSION, MAX_HOPS)
    if raw is None:
        return None
    tick, size, ints_b, states_b, owner, nbr, table_b, flagged, hops = raw
    ints = np.frombuffer(ints_b, dtype=np.int64).reshape(4, size)
    states = np.frombuffer(states_b, dtype=np.float64).reshape(2, size, 2)
    nbr = np.frombuffer(nbr, dtype=np.intp)
    table = np.frombuffer(table_b, dtype=np.float64).reshape(2, nbr.size, 2)
    return tick, Packets(
        ints[0], ints[1], ints[2], states[0], states[1],
        Table(np.frombuffer(owner, dtype=np.intp), nbr, table[0], table[1],
              np.frombuffer(flagged, dtype=bool)),
        ints[3], None if hops is None else np.frombuffer(hops, dtype=np.int64))


def packet_to_txmsg(packets: Packets, idx: int) -> TxMsg:
    """Packet ``idx`` of ``packets`` as a TxMsg (not validated; :func:`encode` does)."""
    rows = (packets.table.owner == idx).nonzero()[0]
    t = packets.table
    hops = None
    if packets.hops is not None and packets.hops[rows].any():
        hops = packets.hops[rows]
    return TxMsg(int(packets.src[idx]), int(packets.seq[idx]), int(packets.tick[idx]),
                 packets.p[idx], packets.v[idx], t.nbr[rows], t.p[rows], t.v[rows],
                 t.flagged[rows], int(packets.applied[idx]), hops)


def packets_to_tx(packets: Packets, idx: int) -> bytes:
    """The ``tx/<src>`` payload of packet ``idx`` of ``packets``."""
    return encode(packet_to_txmsg(packets, idx), check=False)


def tx_to_packets(batch: TxBatch) -> Packets:
    """Packets holding the batch's packets in its order; packet e's table rows have
    owner e (so the table is sorted by owner, and by id within an owner since nbr is
    increasing)."""
    if len(batch) == 0:
        return Packets.empty()
    owner = np.repeat(np.arange(len(batch), dtype=np.intp), np.diff(batch.rows))
    return Packets(batch.src, batch.seq, batch.tick, batch.p, batch.v,
                   Table(owner, batch.nbr, batch.nbr_p, batch.nbr_v, batch.flagged),
                   batch.applied, batch.hops if batch.has_hops.any() else None)


def diags_to_links(msgs: Mapping[int, DiagMsg]) -> LinkDiag:
    """The LinkDiag of one tick from the decoded ``diag`` messages of several robots
    (robot id -> message), sorted by (owner, nbr) as an AgentGroup's own: a J_INVALID PLR
    is NaN again (no estimate yet), J values keep -1 (not evaluated, as LinkDiag has
    them), and a link is flagged when its neighbour is in the owner's alarms."""
    if not msgs:
        return LinkDiag.empty()
    ds = [msgs[i] for i in sorted(msgs)]
    sizes = [d.nbr.size for d in ds]
    plr = np.concatenate([d.plr for d in ds]).astype(np.float64)
    plr[plr == J_INVALID] = np.nan
    return LinkDiag(
        owner=np.repeat(np.array([d.robot for d in ds], dtype=np.intp), sizes),
        nbr=np.concatenate([d.nbr for d in ds]).astype(np.intp),
        mode=np.concatenate([d.mode for d in ds]).astype(np.intp),
        plr=plr,
        j_packet=np.concatenate([d.j_packet for d in ds]).astype(np.float64),
        j_sensor=np.concatenate([d.j_sensor for d in ds]).astype(np.float64),
        flagged=np.concatenate([np.isin(d.nbr, d.alarms) for d in ds]).astype(bool),
    )


# ------------------------------------------------------------- run configuration

_CONFIG_CHUNK = MAX_STR  # characters of JSON per ctl info entry


def encode_config(config: Mapping[str, Any], thresholds: Mapping[str, float] | None = None,
                  extra: Mapping[str, Any] | None = None) -> bytes:
    """The ``ctl/config`` payload the world serves: a ``ctl`` message named ``config``
    whose info holds the run configuration (``RunConfig.to_dict()``), the resolved
    thresholds and ``extra`` (run settings such as the clock) as JSON text, split over
    ``json.0``, ``json.1``, ... entries (an info value is at most MAX_STR characters) with
    their count in ``parts``."""
    text = json.dumps({"config": dict(config),
                       "thresholds": None if thresholds is None else dict(thresholds),
                       "extra": dict(extra or {})},
                      separators=(",", ":"))
    parts = [text[i:i + _CONFIG_CHUNK] for i in range(0, len(text), _CONFIG_CHUNK)] or [""]
    if len(parts) > MAX_INFO - 1:
        raise WireError("value", f"config too large ({len(text)} chars)")
    info: dict[str, Any] = {"parts": len(parts)}
    info.update({f"json.{i}": p for i, p in enumerate(parts)})
    return encode_ctl("config", 0, info)


def decode_config(msg: CtlMsg
                  ) -> tuple[dict[str, Any], dict[str, float] | None, dict[str, Any]]:
    """``(config dict, thresholds or None, extra)`` of a decoded ``config`` ctl message; raises
    WireError("value") if it is not one or its JSON is broken."""
    if not isinstance(msg, CtlMsg) or msg.name != "config":
        raise WireError("kind", "not a config message")
    parts = msg.info.get("parts")
    if type(parts) is not int or not 1 <= parts < MAX_INFO:
        raise WireError("value", "config: bad parts count")
    chunks = [msg.info.get(f"json.{i}") for i in range(parts)]
    if not all(type(c) is str for c in chunks):
        raise WireError("value", "config: missing chunk")
    try:
        data = json.loads("".join(chunks))  # type: ignore[arg-type]
    except ValueError:
        raise WireError("value", "config: bad JSON") from None
    if type(data) is not dict or type(data.get("config")) is not dict:
        raise WireError("value", "config: not a map")
    th = data.get("thresholds")
    if th is not None:
        if type(th) is not dict or not all(
                type(k) is str and type(v) in (int, float) and math.isfinite(v) and v > 0
                for k, v in th.items()):
            raise WireError("value", "config: bad thresholds")
        th = {k: float(v) for k, v in th.items()}
    extra = data.get("extra", {})
    if type(extra) is not dict:
        raise WireError("value", "config: bad extra")
    return data["config"], th, extra
