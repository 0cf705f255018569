"""The robot process: the pure agent state machine (``agent``, ``params``, ``standdown``,
``linkplr``) and its Zenoh node (``node``)."""
