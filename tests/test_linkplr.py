"""GroupPLR: when each robot's PLR windows close, and estimates that do not depend on the
group a robot runs in (fdi sim's one group, an agent process's single robot)."""

from __future__ import annotations

import numpy as np
import pytest

from fdi.agent.linkplr import GroupPLR
from fdi.core.keyed import pair_keys
from fdi.core.plr import PLRParams

IDS = np.array([0, 1, 2, 5, 6])
SENDERS = np.array([0, 1, 2, 3, 5, 6])


def _arrivals(k: int, rng: np.random.Generator, receivers: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Packets of tick k (each sender's seq is k) that reached ``receivers``: 60 % each."""
    r, s = np.meshgrid(receivers, SENDERS, indexing="ij")
    r, s = r.ravel(), s.ravel()
    keep = (r != s) & (rng.random(r.size) < 0.6)
    return pair_keys(r[keep], s[keep]), np.full(int(keep.sum()), k, dtype=np.int64)


def _params(phase: str) -> PLRParams:
    return PLRParams(window_ticks=4, min_samples=2, refit_every=2, window_phase=phase)


@pytest.mark.parametrize("phase", ["aligned", "robot"])
def test_each_robots_windows_close_at_its_own_ticks(phase: str) -> None:
    plr = GroupPLR(IDS, _params(phase))
    closes: dict[int, list[int]] = {int(i): [] for i in IDS}
    k_now = [0]
    for q, est in enumerate(plr.estimators):
        observe = est.observe

        def spy(*args: np.ndarray, _i: int = int(IDS[q]), _obs=observe) -> None:
            closes[_i].append(k_now[0])
            _obs(*args)

        est.observe = spy  # type: ignore[method-assign]
    rng = np.random.default_rng(0)
    for k in range(40):
        k_now[0] = k
        plr.count(*_arrivals(k, rng, IDS))
        plr.tick(k)
    for i, ticks in closes.items():
        phase_i = i % 4 if phase == "robot" else 0
        assert ticks == [k for k in range(1, 40) if (k - phase_i) % 4 == 0], (i, ticks)
    if phase == "robot":  # the robots' windows are spread over the window's ticks
        assert len({t % 4 for ts in closes.values() for t in ts}) == 3  # ids 0,1,2,5,6


@pytest.mark.parametrize("phase", ["aligned", "robot"])
def test_a_robots_estimates_do_not_depend_on_its_group(phase: str) -> None:
    group = GroupPLR(IDS, _params(phase))
    alone = {int(i): GroupPLR(np.array([i]), _params(phase)) for i in IDS}
    rng = np.random.default_rng(1)
    links = pair_keys(np.repeat(IDS, SENDERS.size), np.tile(SENDERS, IDS.size))
    estimated = 0
    for k in range(120):
        keys, seq = _arrivals(k, rng, IDS)
        group.count(keys, seq)
        group.tick(k)
        together = group.estimates(links)
        for i, one in alone.items():
            rows = np.repeat(IDS, SENDERS.size) == i
            mine = np.isin(keys, links[rows])
            one.count(keys[mine], seq[mine])
            one.tick(k)
            np.testing.assert_array_equal(one.estimates(links[rows]), together[rows])
        estimated += int(np.isfinite(together).sum())
    assert estimated > 0  # the comparison saw real estimates, not only nan


def test_window_phase_must_be_known() -> None:
    with pytest.raises(ValueError, match="window_phase"):
        PLRParams(window_phase="staggered")
