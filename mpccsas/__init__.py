"""MPC-CSAS: the pure protocol core (no I/O, no clock, no network)."""

__version__ = "0.1.0"
