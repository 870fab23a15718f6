"""The digital twin: the world on the belt, the RGB-D camera that sees it, simulated drives and valves.

Only the composition root (the command line) imports this package; the cell's core never does.
"""
