"""Random scenes of cuttings on the belt, as the feeder lays them: in order along the belt, or at any
yaw, touching or lying across each other."""

from __future__ import annotations

import math

import numpy as np

from app.sim import cuttings
from app.sim.cuttings import Placed


def scene(rng: np.random.Generator, centre: tuple[float, float], span: tuple[float, float],
          disordered: bool = False, count: int | None = None, first_ident: int = 0,
          unfit: str = "", variety: cuttings.Variety = cuttings.PAPER) -> list[Placed]:
    """Cuttings of `variety` whose petioles fall inside the rectangle `centre` ± `span`/2 (x along the belt);
    `unfit`: each of that kind (app.sim.cuttings.sample)."""
    n = int(count if count is not None else rng.integers(1, 5 if not disordered else 6))
    out: list[Placed] = []
    cx, cy = centre
    for i in range(n):
        c = cuttings.sample(rng, unfit, variety)
        if disordered:
            heading = float(rng.uniform(-math.pi, math.pi))
        else:
            heading = float(rng.choice([0.0, math.pi]) + rng.normal(0, math.radians(4)))
        for _ in range(30):
            px = cx + rng.uniform(-span[0] / 2, span[0] / 2)
            py = cy + rng.uniform(-span[1] / 2, span[1] / 2)
            # Place by the petiole: the cutting's own origin (the cut end, but for a broken stem) lies petiole_u
            # behind it.
            x = px - c.petiole_u * math.cos(heading)
            y = py - c.petiole_u * math.sin(heading)
            clear = all(math.hypot(px - p.petiole(0.0)[0], py - p.petiole(0.0)[1]) > (0.03 if disordered else 0.07)
                        for p in out)
            if clear:
                break
        lift = 0.0
        if disordered:  # lying across an earlier cutting: on top of its stem
            for p in out:
                if math.hypot(x - p.x, y - p.y) < 0.5 * (c.length + p.cutting.length):
                    lift = max(lift, p.lift + p.cutting.stem_minor * 0.6)
        out.append(Placed(c, float(x), float(y), heading, lift, ident=first_ident + i))
    return out
