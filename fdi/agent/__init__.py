"""The robot process: pure agent state machine and (later) its Zenoh node."""
