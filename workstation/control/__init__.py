"""Control: contact detection, the three controllers and the Zenoh-free control loop.

``ControlLoop.step`` turns one synchronised frame into one yaw command and its
telemetry; the live process (:mod:`workstation.live`) and in-process experiments
both drive it.
"""
