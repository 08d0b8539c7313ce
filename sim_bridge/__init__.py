"""Simulator bridge: backends behind a protocol, and the node that owns one."""
