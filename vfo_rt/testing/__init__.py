"""Test helpers that start real parts (simulators, autopilot SITL) for the test-suite."""
