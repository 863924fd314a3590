"""Rerun logging of the live controller (one blueprint, entity paths that mirror the system)."""
