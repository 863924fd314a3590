"""The Franka bridge: motion generator, limits, watchdog, backends and the 1 kHz loop.

See docs/bridge.md for running it and docs/INTERFACES.md for the backend seam.
"""
