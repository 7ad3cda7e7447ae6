"""The training loop behind ``cityweaver train``."""
