"""vfo-rt: VFO way-point following (Michałek & Kozłowski 2009) as a fixed-rate MAVLink service."""

__version__ = "0.1.0"
