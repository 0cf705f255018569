"""The world process: the pure state machine (``world``, ``leader``) and its Zenoh node
(``node``)."""

from fdi.world.world import World, WorldParams

__all__ = ["World", "WorldParams"]
