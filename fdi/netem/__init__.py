"""Network emulation: loss models (pure, :mod:`fdi.netem.loss`) and the relay node.

Only the pure loss models are re-exported here, so importing :mod:`fdi.netem` never pulls
in Zenoh (DESIGN.md §7).
"""

from fdi.netem.loss import (
    GRAMMAR,
    Bernoulli,
    DistanceLoss,
    GEChainCache,
    GilbertElliott,
    LinkLossModel,
    LossModel,
    LossSchedule,
    NoLoss,
    format_link_key,
    link_uniform,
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
