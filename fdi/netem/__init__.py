"""Network emulation: loss models and the radio relay as pure classes, and the relay node.

- :mod:`fdi.core.stream` (in the core since the world draws its deadline misses from it
  too): the counter-based random stream of every loss decision;
- :mod:`fdi.netem.models`: link loss models (none, Bernoulli, Gilbert-Elliott,
  distance-dependent) and the schedules that switch between them;
- :mod:`fdi.netem.spec`: the ``MODEL[:ARGS][@START_S]`` grammar;
- :mod:`fdi.netem.channel`: :class:`LossModel`, the channel's losses per directed link;
- :mod:`fdi.netem.relay`: :class:`Relay`, range gate plus losses, one inbox per receiver;
- :mod:`fdi.netem.node`: the relay's Zenoh node.

The pure pieces are re-exported here; importing :mod:`fdi.netem` never pulls in Zenoh.
"""

from fdi.core.stream import link_uniform
from fdi.netem.channel import LossModel
from fdi.netem.models import (
    Bernoulli,
    DistanceLoss,
    GEChainCache,
    GilbertElliott,
    LinkLossModel,
    LossSchedule,
    NoLoss,
)
from fdi.netem.spec import (
    GRAMMAR,
    format_link_key,
    parse_link_key,
    parse_link_overrides,
    parse_loss_spec,
    parse_loss_specs,
)

__all__ = [
    "GRAMMAR",
    "Bernoulli",
    "DistanceLoss",
    "GEChainCache",
    "GilbertElliott",
    "LinkLossModel",
    "LossModel",
    "LossSchedule",
    "NoLoss",
    "format_link_key",
    "link_uniform",
    "parse_link_key",
    "parse_link_overrides",
    "parse_loss_spec",
    "parse_loss_specs",
]
