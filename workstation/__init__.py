"""Workstation side: bridge, simulated world, controller, models, data, experiments."""

__version__ = "0.1.0"
