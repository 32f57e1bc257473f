"""Fault injection: what the machine and the user do to a run directory."""
