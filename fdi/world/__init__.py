"""The world process's pure state machine and (later) its Zenoh node."""

from fdi.world.world import World, WorldParams

__all__ = ["World", "WorldParams"]
