"""Grading, as a grader at the belt would check it: a cutting made for each reason, seen over frames by the real
detector, localiser and tracker, gets that reason; a fit one gets none; an uncertain one waits; and on the cell,
an unfit cutting rides off into the reject bin while the fit ones are stuck."""

import math
from dataclasses import replace

import numpy as np
import pytest

from app import calibration, config
from app.cell import report
from app.cell.grading import REASONS, Grader, GradingConfig
from app.cli import DEFAULT_WEIGHTS
from app.perception import pipeline
from app.perception.detector import Detector
from app.perception.localize import PETIOLE, STEM_END
from app.sim import cell, cuttings, render, truth
from app.sim.cuttings import Placed


@pytest.fixture(scope="module")
def detector():
    return Detector.open(DEFAULT_WEIGHTS)


@pytest.fixture(scope="module")
def seen(cfg):
    """Frames of the twin's true camera through the cell's calibrated perception."""
    rend = render.Renderer(truth.CAMERA, truth.T_BASE_CAMERA, cfg.belt.height, seed=5)
    loc = pipeline.localizer(cfg, calibration.load_camera(), calibration.load_handeye().T_base_camera)
    return rend, loc


class Det:
    def __init__(self, cls: int, conf: float, grasp) -> None:
        self.cls, self.conf, self.grasp = cls, conf, (float(grasp[0]), float(grasp[1]))
        self.box = (self.grasp[0] - 10, self.grasp[1] - 10, self.grasp[0] + 10, self.grasp[1] + 10)


def _verdicts(cfg, seen, placed: list[Placed], detect, frames: int = 8) -> dict[int, str | None]:
    """The grader's verdict on the track of each cutting's petiole ("no track" where none is), after `frames`
    frames of the belt carrying them 1 cm a frame."""
    rend, loc = seen
    rng = np.random.default_rng(7)
    cfg = replace(cfg, belt=replace(cfg.belt, speed=0.05))  # the scenes were laid for 1 cm a frame
    tracker = pipeline.tracker(cfg)
    tracker.belt.command(0.0, True)
    grader = Grader(GradingConfig.from_config(cfg))
    speed = cfg.belt.speed
    for k in range(frames):
        t = 0.2 * k + 1.0  # the belt at full speed since 0
        dx = speed * (t - 0.5 * cfg.belt.ramp_s)
        moved = [Placed(p.cutting, p.x + dx, p.y, p.heading, p.lift, p.ident) for p in placed]
        frame, truths = rend.render(moved, rng)
        tracker.update(loc.observe(detect(frame, truths), frame.depth, t, frame.rgb), t)
    out: dict[int, str | None] = {}
    tracks = tracker.tracks()
    bh = cfg.belt.height
    for p in placed:
        at = p.petiole(bh)[:2] + np.array([speed * (0.2 * (frames - 1) + 1.0 - 0.5 * cfg.belt.ramp_s), 0.0])
        t = min(tracks, key=lambda t: float(np.linalg.norm(t.xy - at)))
        out[p.ident] = grader.judge(t, tracks) if np.linalg.norm(t.xy - at) < 0.005 else "no track"
    return out


def _lay(c: cuttings.Cutting, x: float, y: float, heading: float, ident: int, lift: float = 0.0) -> Placed:
    """Laid by its petiole at (x, y)."""
    return Placed(c, x - c.petiole_u * math.cos(heading), y - c.petiole_u * math.sin(heading), heading, lift, ident)


def test_each_unfit_cutting_gets_its_reason_and_the_fit_ones_none(cfg, seen, detector):
    rng = np.random.default_rng(11)
    # Side by side across the belt, 3 cm apart: no stem near another's.
    placed = [_lay(cuttings.sample(rng), -0.20, 0.26, 0.0, 0),
              _lay(cuttings.sample(rng, "short"), -0.05, 0.29, math.pi, 1),
              _lay(cuttings.sample(rng, "long"), 0.10, 0.32, 0.0, 2),
              _lay(cuttings.sample(rng, "broken"), -0.12, 0.35, math.pi, 3),
              _lay(cuttings.sample(rng), 0.06, 0.38, math.pi, 4)]

    def detect(frame, truths):
        return detector.detect(frame.rgb)

    got = _verdicts(cfg, seen, placed, detect)
    assert got == {0: None, 1: "too short", 2: "too long", 3: "bent", 4: None}


def test_a_crossed_pair_is_rejected_both_and_a_neighbour_beside_it_is_not(cfg, seen, detector):
    """b lies across a's bare stem, 2 cm below a's petiole, on top of it; c lies 18 cm on."""
    rng = np.random.default_rng(6)
    ca, cb = cuttings.sample(rng), cuttings.sample(rng)
    a = _lay(ca, -0.10, 0.31, 0.0, 0)
    up = np.array([0.0, 1.0])
    b = Placed(cb, -0.12, 0.31 - 0.015, math.pi / 2, ca.stem_minor * 0.6, 1)
    c = _lay(cuttings.sample(rng), 0.08, 0.31, math.pi, 2)

    def detect(frame, truths):
        return detector.detect(frame.rgb)

    assert np.linalg.norm(b.stem_end(0.0)[:2] + 0.015 * up - a.to_world(np.array([a.cutting.petiole_u - 0.02, 0, 0]),
                                                                        0.0)[0, :2]) < 1e-9
    assert _verdicts(cfg, seen, [a, b, c], detect) == {0: "crossed", 1: "crossed", 2: None}


def test_in_a_row_a_cutting_on_the_next_ones_leaves_is_crossed_and_the_next_is_not(cfg, seen):
    """As the ordered feeder may lay them: a row along the belt, tips upstream, petioles 9 cm apart, so a lies on
    b's leaves (b has about 12 cm of stem and leaves above its petiole); b's petiole is clear of a. What the
    detector saw, set: both petioles and both cut ends (the real detector barely sees a petiole lying on leaves,
    and the cell then refuses it unconfirmed)."""
    rng = np.random.default_rng(4)
    a = _lay(cuttings.sample(rng), 0.02, 0.31, math.pi, 0)
    b = _lay(cuttings.sample(rng), 0.02 + 0.09, 0.31, math.pi, 1)

    def detect(frame, truths):
        return [Det(PETIOLE, 0.9, tr.petiole_px) for tr in truths] + [
            Det(STEM_END, 0.9, tr.stem_end_px) for tr in truths]

    assert _verdicts(cfg, seen, [b, a], detect) == {0: "crossed", 1: None}


def test_a_faint_petiole_and_a_cut_end_never_seen_are_rejected(cfg, seen):
    """What the detector saw, set: one cutting seen only faintly, one whose cut end was never found."""
    rng = np.random.default_rng(3)
    placed = [_lay(cuttings.sample(rng), -0.15, 0.27, 0.0, 0), _lay(cuttings.sample(rng), 0.0, 0.31, 0.0, 1),
              _lay(cuttings.sample(rng), 0.15, 0.35, 0.0, 2)]

    def detect(frame, truths):
        dets = []
        for tr in truths:
            dets.append(Det(PETIOLE, 0.26 if tr.ident == 0 else 0.9, tr.petiole_px))
            if tr.ident != 1:
                dets.append(Det(STEM_END, 0.9, tr.stem_end_px))
        return dets

    assert _verdicts(cfg, seen, placed, detect) == {0: "faint", 1: "no cut end", 2: None}


def test_a_cutting_is_judged_only_once_frames_could_show_it(cfg, seen):
    """Two frames are not enough to say a cut end is missing, nor a length known too loosely to be out of range."""
    rng = np.random.default_rng(3)
    placed = [_lay(cuttings.sample(rng, "short"), -0.10, 0.28, 0.0, 0), _lay(cuttings.sample(rng), 0.05, 0.34, 0.0, 1)]

    def detect(frame, truths):
        return [Det(PETIOLE, 0.9, tr.petiole_px) for tr in truths] + [
            Det(STEM_END, 0.9, tr.stem_end_px) for tr in truths if tr.ident == 0]

    assert _verdicts(cfg, seen, placed, detect, frames=3) == {0: None, 1: None}
    assert _verdicts(cfg, seen, placed, detect, frames=8) == {0: "too short", 1: "no cut end"}


def test_grading_config_switches_each_criterion_off(tmp_path, cfg):
    path = tmp_path / "cell.toml"
    text = config.DEFAULT_PATH.read_text(encoding="utf-8")
    path.write_text(text.replace("length_range = [0.032, 0.048]", "length_range = false")
                    .replace("min_confidence = 0.3", "min_confidence = false"), encoding="utf-8")
    g = GradingConfig.from_config(config.load(path))
    assert g.length_range is None and g.min_confidence is None and g.touch == 0.008
    path.write_text(text.replace("length_range = [0.032, 0.048]", "length_range = [0.05, 0.03]"), encoding="utf-8")
    with pytest.raises(config.ConfigError, match="grading.length_range"):
        GradingConfig.from_config(config.load(path))
    assert set(REASONS) == {"too short", "too long", "no cut end", "crossed", "bent", "faint"}


def test_an_unfit_cutting_rides_off_into_the_reject_bin_and_the_fit_ones_are_stuck(cfg, detector, tmp_path,
                                                                                   lay_short_first):
    r = cell.TwinRun(cfg, detector, cell.SimConfig(cuttings=2, seed=3, unfit=0.0), tmp_path)
    try:
        first = lay_short_first(r.world)
        r.start()
        assert r.until(lambda: r.done() and first.ident in r.fates, 300.0)
        rep = r.report()
    finally:
        r.close()
    assert rep["planted"] == 2 and first.ident not in {res["ident"] for res in r.plant.results}
    # Nothing else was graded out: a faint track (a leaf taken for a petiole) is not counted as a cutting.
    assert rep["rejected_by_reason"] == {"too short": 1}
    assert r.fates[first.ident] == ("rejected", "too short")
    assert rep["grading"]["precision"] == 1.0 and rep["grading"]["by_kind"]["short"]["recall"] == 1.0
    # The confusion says what became of each true kind; pooled, it gives the same figures as the run's own.
    assert rep["grading"]["confusion"]["short"] == {"too short": 1}
    assert rep["grading"]["confusion"]["fit"].get("stuck") == 2
    pooled = report.grading_pooled(rep["grading"]["confusion"])
    assert pooled["precision"] == 1.0 and pooled["by_kind"]["short"] == {"cases": 1, "recall": 1.0}


def test_runs_pool_by_their_confusions_per_reason_and_kind():
    # Two runs: 10 short cuttings, 9 rejected as too short; 10 crossed, 8 rejected as crossed and one of them as
    # too short; 2 fit ones rejected, one as too short and one as crossed; one bent one said "no cut end".
    a = {"fit": {"stuck": 30, "too short": 1}, "short": {"too short": 5, "stuck": 1}, "crossed": {"crossed": 4}}
    b = {"fit": {"stuck": 28, "crossed": 1}, "short": {"too short": 4}, "crossed": {"crossed": 4, "too short": 1,
         "unaccounted": 1}, "broken": {"no cut end": 1}}
    added = {k: {f: a.get(k, {}).get(f, 0) + b.get(k, {}).get(f, 0) for f in {*a.get(k, {}), *b.get(k, {})}}
             for k in {*a, *b}}
    g = report.grading_pooled(added)
    assert g["precision"] == pytest.approx(19 / 21)  # 21 rejected, 2 of them fit
    assert g["recall"] == pytest.approx(19 / 21)  # 21 unfit, 19 rejected for some reason
    assert g["by_reason"]["too short"] == {"rejected": 11, "precision": pytest.approx(9 / 11)}
    assert g["by_reason"]["crossed"]["precision"] == pytest.approx(8 / 9)
    assert g["by_kind"]["crossed"] == {"cases": 10, "recall": pytest.approx(0.8)}
    assert g["by_kind"]["broken"]["recall"] == 1.0  # "no cut end" names a broken cutting


def test_bench_pool_adds_runs_and_refuses_what_is_no_report(tmp_path, capsys):
    import json

    from app import cli

    run = {"cycle_s": 3.0, "lower_bound_s": 2.5, "planted": 31, "handled": 32, "depth_ok_pct": 100.0,
           "vertical_ok_pct": 100.0, "damage_pct": 0.0, "passed_unpicked_fit": 0, "refused_fit": {},
           "grading": {"confusion": {"fit": {"stuck": 31}, "short": {"too short": 2}}}}
    paths = []
    for k, planted in enumerate((31, 32)):
        p = tmp_path / f"run{k}.json"
        p.write_text(json.dumps(run | {"planted": planted, "depth_ok_pct": 100.0 - 10 * k}))
        paths.append(str(p))
    assert cli.main(["bench", "pool", *paths]) == 0
    got = json.loads(capsys.readouterr().out)["pooled"]
    assert got["handled"] == 64 and got["planted"] == 63
    assert got["depth_ok_pct"] == pytest.approx((31 * 100 + 32 * 90) / 63)
    assert got["grading"]["by_kind"]["short"] == {"cases": 4, "recall": 1.0}
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    assert cli.main(["bench", "pool", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a bench cell report" in err[0]
