"""vfo-sim: a software-in-the-loop rover speaking MAVLink like ArduPilot Rover in GUIDED.

Layers: `plant` (unicycle / differential drive), `sensor` (odometry noise, delay, drops),
`vehicle` (the MAVLink behaviour, sans IO), `transport` (vfo_rt.io.links for TCP / UDP / serial),
`runner` (real-time, sped-up or lockstep clock) and `cli` (the `vfo-sim` command).
"""
