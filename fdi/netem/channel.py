"""The emulated radio channel's losses: a default schedule, per-link overrides, a seed.

:class:`LossModel` is what the relay and the in-process simulator call.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, TypeAlias

import numpy as np
from numpy.typing import ArrayLike

from fdi.core.stream import ID_LIMIT, check_ids, check_seed, link_keys
from fdi.netem.models import (
    DistanceLoss,
    GEChainCache,
    GilbertElliott,
    LinkLossModel,
    LossSchedule,
    NoLoss,
    dist_array,
)
from fdi.netem.spec import format_link_key, parse_link_overrides, parse_loss_specs

FloatArray: TypeAlias = np.ndarray
BoolArray: TypeAlias = np.ndarray
IntArray: TypeAlias = np.ndarray


def _as_schedule(x: LossSchedule | LinkLossModel | None) -> LossSchedule:
    if x is None:
        return LossSchedule()
    if isinstance(x, LossSchedule):
        return x
    return LossSchedule.constant(x)


class LossModel:
    """The emulated radio channel's losses: a default schedule, per-link overrides, a seed.

    ``overrides`` maps a directed link ``(src, dst)`` to the schedule that replaces the
    default for that link (a bare model means "from t = 0"). Every decision is a pure
    function of ``(seed, src, dst, seq)``, the time ``t`` (which picks the model) and the
    distance (docs/design.md §3.6); the only state kept is :class:`GEChainCache` memos,
    which never change a result.
    """

    def __init__(
        self,
        default: LossSchedule | LinkLossModel | None = None,
        overrides: Mapping[tuple[int, int], LossSchedule | LinkLossModel] | None = None,
        seed: int = 0,
    ) -> None:
        self.seed = int(seed)
        check_seed(self.seed)
        self.default = _as_schedule(default)
        self.overrides: dict[tuple[int, int], LossSchedule] = {}
        for link, sched in (overrides or {}).items():
            try:
                src, dst = (int(v) for v in link)
            except (TypeError, ValueError):
                raise ValueError(f"override key must be a (src, dst) pair, got {link!r}") from None
            if not (0 <= src < ID_LIMIT and 0 <= dst < ID_LIMIT) or src == dst:
                raise ValueError(f"override key {link!r} is not a link between two robot ids")
            self.overrides[(src, dst)] = _as_schedule(sched)
        links = sorted(self.overrides)
        self._ov_links = links
        self._ov_keys = link_keys(
            np.array([s for s, _ in links], dtype=np.int64),
            np.array([d for _, d in links], dtype=np.int64),
        )
        self._caches: dict[tuple[GilbertElliott, int], GEChainCache] = {}

    @classmethod
    def from_specs(
        cls,
        default: Sequence[str] = (),
        links: Mapping[str, str | Sequence[str]] | None = None,
        seed: int = 0,
    ) -> LossModel:
        """Build from CLI specs and a scenario-file ``{"SRC->DST": [specs]}`` mapping."""
        return cls(parse_loss_specs(default), parse_link_overrides(links or {}), seed)

    def describe(self) -> dict[str, Any]:
        """The parameters as plain data (specs), for writing beside a run's record."""
        return {
            "seed": self.seed,
            "default": self.default.specs(),
            "links": {format_link_key(s, d): v.specs() for (s, d), v in self.overrides.items()},
        }

    def cache_for(self, model: GilbertElliott) -> GEChainCache:
        """The chain memo this channel uses for ``model``."""
        key = (model, self.seed)
        cache = self._caches.get(key)
        if cache is None:
            cache = self._caches[key] = GEChainCache(model, self.seed)
        return cache

    def schedule_for(self, src: int, dst: int) -> LossSchedule:
        """The schedule governing the directed link ``src -> dst``."""
        return self.overrides.get((int(src), int(dst)), self.default)

    def model_at(self, src: int, dst: int, t: float) -> LinkLossModel:
        """The link model in force on ``src -> dst`` at time ``t``."""
        return self.schedule_for(src, dst).model_at(t)

    def _groups(
        self, src: IntArray, dst: IntArray, t: float
    ) -> list[tuple[LinkLossModel, BoolArray]]:
        """(model, row mask) for each model in force at ``t`` across the given links."""
        if not (isinstance(t, int | float | np.floating | np.integer) and math.isfinite(t)):
            raise ValueError(f"t must be a finite time in seconds, got {t!r}")
        if not self._ov_links:
            return [(self.default.model_at(t), np.ones(src.shape, dtype=bool))]
        keys = link_keys(src, dst)
        by_model: dict[LinkLossModel, list[int]] = {}
        for i, link in enumerate(self._ov_links):
            by_model.setdefault(self.overrides[link].model_at(t), []).append(i)
        out = [(self.default.model_at(t), ~np.isin(keys, self._ov_keys))]
        for model, idx in by_model.items():
            out.append((model, np.isin(keys, self._ov_keys[idx])))
        return [(m, mask) for m, mask in out if mask.any()]

    def _prep(
        self, src: ArrayLike, dst: ArrayLike, seq: ArrayLike | None, dist: ArrayLike | None
    ) -> tuple[tuple[int, ...], IntArray, IntArray, IntArray | None, FloatArray | None]:
        arrs: list[np.ndarray] = [check_ids("src", src), check_ids("dst", dst)]
        if seq is not None:
            arrs.append(check_ids("seq", seq))
        if dist is not None:
            arrs.append(np.asarray(dist, dtype=np.float64))
        b = np.broadcast_arrays(*arrs)
        shape = b[0].shape
        flat = [x.ravel() for x in b]
        s, d = flat[0], flat[1]
        q = flat[2] if seq is not None else None
        r = flat[-1] if dist is not None else None
        return shape, s, d, q, r

    def drop(
        self,
        src: ArrayLike,
        dst: ArrayLike,
        seq: ArrayLike,
        t: float,
        dist: ArrayLike | None = None,
    ) -> BoolArray:
        """Whether each packet ``seq`` on link ``src -> dst`` is lost, at time ``t``.

        Arrays broadcast; ``dist`` (metres) is needed only if a :class:`DistanceLoss` is
        in force. A pure function of ``(seed, src, dst, seq)``, ``t`` and ``dist``
        (docs/design.md §3.6).
        """
        shape, s, d, q, r = self._prep(src, dst, seq, dist)
        assert q is not None
        out = np.zeros(s.shape, dtype=bool)
        for model, mask in self._groups(s, d, t):
            if isinstance(model, NoLoss):
                continue
            rm = None if r is None else r[mask]
            if isinstance(model, GilbertElliott):
                res = model.drop(self.seed, s[mask], d[mask], q[mask], rm, self.cache_for(model))
            else:
                res = model.drop(self.seed, s[mask], d[mask], q[mask], rm)
            out[mask] = res
        return out.reshape(shape)

    def true_loss(
        self,
        src: ArrayLike,
        dst: ArrayLike,
        t: float,
        dist: ArrayLike | None = None,
        seq: ArrayLike | None = None,
    ) -> FloatArray:
        """The loss probability each link has at time ``t`` (what a PLR estimate targets).

        The model's probability for Bernoulli / distance / none. For Gilbert-Elliott, the
        loss probability of the chain's state at ``seq`` if given; otherwise of the state
        at the last packet :meth:`drop` evaluated on that link, or the stationary mean
        loss for a link not seen yet.
        """
        shape, s, d, q, r = self._prep(src, dst, seq, dist)
        out = np.zeros(s.shape, dtype=np.float64)
        for model, mask in self._groups(s, d, t):
            rm = None if r is None else r[mask]
            if isinstance(model, GilbertElliott):
                cache = self.cache_for(model)
                if q is not None:
                    out[mask] = model.state_loss(self.seed, s[mask], d[mask], q[mask], rm, cache)
                else:
                    last_seq, bad = cache.lookup(s[mask], d[mask])
                    vals = np.where(bad, model.loss_bad, model.loss_good)
                    out[mask] = np.where(last_seq >= 0, vals, model.mean_loss())
            elif isinstance(model, DistanceLoss):
                out[mask] = model.prob(dist_array(rm, (int(mask.sum()),)))
            else:
                out[mask] = model.mean_loss()
        return out.reshape(shape)

    def mean_loss(
        self, src: ArrayLike, dst: ArrayLike, t: float, dist: ArrayLike | None = None
    ) -> FloatArray:
        """Long-run loss probability of the model in force on each link at time ``t``."""
        shape, s, d, _, r = self._prep(src, dst, None, dist)
        out = np.zeros(s.shape, dtype=np.float64)
        for model, mask in self._groups(s, d, t):
            if isinstance(model, DistanceLoss):
                rm = None if r is None else r[mask]
                out[mask] = model.mean_loss(dist_array(rm, (int(mask.sum()),)))
            else:
                out[mask] = model.mean_loss()
        return out.reshape(shape)
