"""Edge agent of the tactile finger (Raspberry Pi): capture, timestamp, stream.

Imports only numpy, opencv, msgpack, zenoh (and picamera2/gpiozero on a Pi):
never torch, rerun or mujoco.
"""

__version__ = "0.1.0"
