"""Examples of pilco plug-ins (``system.kind = "python"``); see examples/heavy_pendulum.py."""
