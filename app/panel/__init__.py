"""The operator's panel: a touchscreen page served by the cell's own process (settings, auth, camera, server)."""
