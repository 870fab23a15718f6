"""Recording what the cell did (MCAP, Foxglove schemas) and replaying recorded frames."""
