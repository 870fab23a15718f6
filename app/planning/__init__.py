"""Joint-space motion planning: 3-5-3 polynomials timed by PSO, the reference optimum, and ruckig."""
