"""Relational reachability of the caged loop: zonotopes with an interval remainder over
the traced step (docs/reachability.md)."""
