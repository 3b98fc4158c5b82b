"""The simulated robot: physics and roads behind gpiozero mock pins, in real or virtual time.

- `robotd.sim.roads`: the five roads of the paper (``ROADS``), seeded ground processes.
- `robotd.sim.physics`: motors, wheel-ground traction, skid-steer body (`RobotPhysics`).
- `robotd.sim.backend`: `SimFactory` (MockFactory with a sim clock), `SimulatedRobot`.
- `robotd.sim.faults`: `Fault` kinds to inject (encoder and motor faults).
- `robotd.sim.realtime`: `RealtimeDriver`, the thread for ``robotd sim``.
- `robotd.sim.virtual`: `run_virtual`, one campaign run as fast as the CPU allows.

See docs/simulator.md. Nothing heavy is imported here.
"""
