"""Servo streaming and valve I/O over CAN, and the control loop that keeps the arm safe.

- settings: the [bus], [valves] and [control] sections of the cell configuration, validated at start.
- clock: the one Clock (monotonic, or manual for tests) and the absolute-deadline Ticker.
- cia402: the drive profile's objects, statusword decoding and the controlword towards a state.
- master: the CANopen master of six CiA 402 drives (and the CiA 401 valve node): boot, then cyclic frames.
- valves: the valve commands and their safe state, the CiA 401 node and Jetson GPIO behind one interface.
- supervisor: setpoint validation, the controlled-stop ramp, faults and their causes.
- _rtcore.c / rtcore: the real-time core, the stream at the SYNC rate on a native thread off the GIL, with
  every check and the stop ramp; its ctypes binding (CoreLoop, and CoreBus for SDO/NMT through it).
- loop: the same stream as a Python thread, where the core is not built.
- stream: boot the master on a bus and choose the stream ([control] rt_core).
- fdbus: python-can over a socket that carries struct can_frame (a socket pair's end, as a CAN_RAW socket).

Nothing here imports app.sim: simulated drives are handed in as a python-can bus by whoever composes the cell.
"""
