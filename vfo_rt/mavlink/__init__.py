"""mavlink layer."""
