"""From pixels to grasp targets: back-projection, depth holes, and tracks that keep their identity."""

import math
from dataclasses import dataclass

import numpy as np
import pytest

from app import calibration, transforms
from app.perception import refine
from app.perception.localize import PETIOLE, STEM_END, Localizer, LocalizerConfig, robust_depth
from app.perception.tracker import Tracker, TrackerConfig
from app.sim import cuttings, render


@dataclass(frozen=True)
class Det:
    cls: int
    conf: float
    grasp: tuple[float, float]

    @property
    def box(self) -> tuple[float, float, float, float]:
        u, v = self.grasp
        return (u - 10, v - 10, u + 10, v + 10)


@pytest.fixture(scope="module")
def cam():
    # The design's camera (principal point at the image centre), not the shipped calibration: the hand
    # computations below rely on it.
    K = np.array([[1100.0, 0.0, 640.0], [0.0, 1100.0, 512.0], [0.0, 0.0, 1.0]])
    return calibration.CameraInfo(1280, 1024, K, np.array([-0.05, 0.02, 0.0, 0.0, 0.0]))


@pytest.fixture(scope="module")
def T():
    # The design's mount: 0.6 m above the belt, looking straight down.
    return transforms.make([0.0, 0.32, 0.8], (math.pi, 0.0, 0.0))


def test_back_projection_matches_a_hand_computation(cam, T, cfg):
    loc = Localizer(cam, T, LocalizerConfig(cfg.belt.height))
    # The principal point sees straight down the optical axis: base (tx, ty, tz − Z).
    depth = np.zeros((cam.height, cam.width), np.uint16)
    depth[500:525, 628:653] = 588  # mm: the top of a stem lying on another cutting, 7 mm above the belt
    p = loc.point(640.0, 512.0, depth)
    z = 0.588 + 0.0024
    assert p.source == "depth"
    assert np.allclose(p.xyz, [T[0, 3], T[1, 3], T[2, 3] - z], atol=1e-6)
    depth[500:525, 628:653] = 595  # on the belt: depth and plane agree and are fused
    p = loc.point(640.0, 512.0, depth)
    assert p.source == "fused" and abs(p.xyz[2] - (cfg.belt.height + 0.0024)) < 0.0005
    # Off axis: x = (u − cx)/fx · Z after undistortion; with no depth the belt plane gives Z.
    u, v = 900.0, 300.0
    xy = cam.undistort(np.array([[u, v]]))[0]
    zp = T[2, 3] - (cfg.belt.height + 0.0024)
    q = loc.point(u, v, None)
    assert q.source == "plane"
    assert np.allclose(q.xyz, T[:3, :3] @ np.array([xy[0] * zp, xy[1] * zp, zp]) + T[:3, 3], atol=1e-9)


def test_depth_holes_and_outliers_are_rejected():
    d = np.zeros((20, 20), np.uint16)
    d[5:15, 5:15] = 600
    d[9, 9] = 0
    d[10, 10] = 0
    d[8, 8] = 900  # a speck of wrong depth
    z, sd, n = robust_depth(d, 10, 10, 7)
    assert z == pytest.approx(0.600) and n == 49 - 3 and sd < 0.001
    assert robust_depth(np.zeros((20, 20), np.uint16), 10, 10, 7)[2] == 0


def test_frame_with_no_valid_depth_uses_the_belt_plane(cam, T, cfg):
    loc = Localizer(cam, T, LocalizerConfig(cfg.belt.height))
    p = loc.point(700.0, 600.0, np.zeros((cam.height, cam.width), np.uint16))
    assert p.source == "plane" and p.xyz[2] == pytest.approx(cfg.belt.height + 0.0024)


def _one(rend, rng, x: float, y: float, heading: float, ident: int):
    """A frame of one cutting lying at (x, y) on the belt, and its truth."""
    frame, (tr,) = rend.render([cuttings.Placed(cuttings.sample(rng), x, y, heading, ident=ident)], rng)
    return frame, tr


def test_rendered_cuttings_localise_within_a_millimetre_and_give_their_yaw(cam, T, cfg):
    rng = np.random.default_rng(4)
    rend = render.Renderer(cam, T, cfg.belt.height, seed=2)
    loc = Localizer(cam, T, LocalizerConfig(cfg.belt.height))
    errs, yaw_errs = [], []
    for k in range(4):
        frame, tr = _one(rend, rng, -0.05 + 0.1 * k, 0.30, rng.uniform(-math.pi, math.pi), k)
        dets = [Det(PETIOLE, 0.9, tr.petiole_px), Det(STEM_END, 0.9, tr.stem_end_px)]
        (obs,) = loc.observe(dets, frame.depth, 0.0)
        errs.append(np.abs(obs.petiole.xyz - np.array(tr.petiole_xyz)))
        yaw_errs.append(abs(math.atan2(math.sin(obs.yaw - tr.yaw), math.cos(obs.yaw - tr.yaw))))
    assert np.max(errs) < 1.0e-3
    assert np.degrees(max(yaw_errs)) < 1.0


def _observe_belt(loc, rend, rng, placed_at, t, belt_speed, hide=()):
    moved = [cuttings.Placed(p.cutting, p.x + belt_speed * t, p.y, p.heading, ident=p.ident) for p in placed_at]
    frame, truths = rend.render(moved, rng)
    dets = []
    for tr in truths:
        if tr.ident in hide:
            continue
        dets += [Det(PETIOLE, 0.9, tr.petiole_px), Det(STEM_END, 0.9, tr.stem_end_px)]
    return loc.observe(dets, frame.depth, t), {tr.ident: tr for tr in truths}


def test_a_cutting_lost_for_some_frames_is_found_again_with_its_identity(cam, T, cfg):
    rng = np.random.default_rng(8)
    rend = render.Renderer(cam, T, cfg.belt.height, seed=3)
    loc = Localizer(cam, T, LocalizerConfig(cfg.belt.height))
    tracker = Tracker(TrackerConfig(belt_speed_prior=0.03))
    placed = [cuttings.Placed(cuttings.sample(rng), -0.20, 0.30, 0.0, ident=0),
              cuttings.Placed(cuttings.sample(rng), -0.05, 0.34, math.pi, ident=1)]
    ids: dict[int, set] = {0: set(), 1: set()}
    dt, speed = 0.1, 0.04
    for k in range(30):
        t = k * dt
        hide = {1} if 10 <= k < 15 else set()  # cutting 1 hidden (a leaf over it, the arm) for 0.5 s
        obs, truth = _observe_belt(loc, rend, rng, placed, t, speed, hide)
        tracks = tracker.update(obs, t)
        for tr in truth.values():
            if tr.ident in hide:
                continue
            near = min(tracks, key=lambda s: np.linalg.norm(s.xy - tr.petiole_xyz[:2]))
            assert np.linalg.norm(near.xy - tr.petiole_xyz[:2]) < 0.003
            if k > 3:
                ids[tr.ident].add(near.ident)
    assert len(ids[0]) == 1 and len(ids[1]) == 1 and ids[0] != ids[1]
    assert tracker.belt_speed() == pytest.approx(speed, abs=0.002)
    # Prediction one second ahead against where the cutting then is.
    (track,) = [s for s in tracker.tracks() if s.ident in ids[0]]
    ahead = tracker.predict(track.ident, track.stamp + 1.0)
    truth_then = np.array(placed[0].petiole(cfg.belt.height)[:2]) + [speed * (track.stamp + 1.0), 0.0]
    assert np.linalg.norm(ahead.xy - truth_then) < 0.002
    assert ahead.position_sigma > track.position_sigma


def test_a_box_cut_by_the_image_edge_is_not_taken_for_a_petiole(cam, T):
    loc = Localizer(cam, T, LocalizerConfig(0.2))
    whole = Det(PETIOLE, 0.9, (640.0, 512.0))
    cut = Det(PETIOLE, 0.9, (5.0, 512.0))  # its box reaches past u = 0: its centre is pulled inwards
    obs = loc.observe([whole, cut], None, 0.0)
    assert len(obs) == 1 and obs[0].petiole.pixel == (640.0, 512.0)


def test_a_newly_seen_cutting_rides_at_the_belt_speed_the_other_tracks_show():
    from app.perception.localize import CuttingObservation, WorldPoint

    rng = np.random.default_rng(0)
    speed, sigma = 0.05, 0.0006
    tracker = Tracker(TrackerConfig(belt_speed_prior=0.03))  # the configured speed is off by 40 %

    def obs(x0: float, t: float) -> CuttingObservation:
        xyz = np.array([x0 + speed * t, 0.32, 0.2024]) + rng.normal(0, sigma, 3) * [1, 1, 0]
        wp = WorldPoint(xyz, np.diag([sigma**2, sigma**2, 1e-8]), PETIOLE, 0.9, (0.0, 0.0), "fused", 49)
        return CuttingObservation(wp, 0.0, 0.05, None, t)

    for k in range(40):  # two cuttings tracked for 4 s at 10 Hz tell the belt's speed
        tracker.update([obs(-0.30, k / 10), obs(-0.15, k / 10)], k / 10)
    assert tracker.belt_speed() == pytest.approx(speed, abs=0.001)
    for k in range(40, 43):  # a third cutting comes into view: three frames, and it is confirmed
        tracker.update([obs(-0.30, k / 10), obs(-0.15, k / 10), obs(-0.33 - 4.0 * speed, k / 10)], k / 10)
    new = max(tracker.tracks(), key=lambda s: s.ident)
    assert new.confirmed and new.hits == 3
    ahead = tracker.predict(new.ident, 4.2 + 1.0)
    truth = -0.33 - 4.0 * speed + speed * 5.2
    assert abs(ahead.xy[0] - truth) < 0.002  # where the gripper will find it a second later


def test_one_wrongly_paired_stem_end_does_not_turn_the_tracks_yaw():
    from app.perception.localize import CuttingObservation, WorldPoint

    tracker = Tracker(TrackerConfig(belt_speed_prior=0.05))
    for k in range(12):
        yaw = math.radians(50.0) if k == 8 else math.radians(5.0)  # frame 8 paired a neighbour's stem end
        xyz = np.array([0.05 * k / 10, 0.32, 0.2024])
        wp = WorldPoint(xyz, np.diag([3e-7, 3e-7, 1e-8]), PETIOLE, 0.9, (0.0, 0.0), "fused", 49)
        tracker.update([CuttingObservation(wp, yaw, 0.02, None, k / 10)], k / 10)
        (s,) = tracker.tracks()
        assert abs(math.degrees(s.yaw) - 5.0) < 1.0


BELT_SPEED = 0.05  # m/s of the belt under the hand-made observations below


def _on_belt(x: float, y: float, t: float, sigma: float = 0.0006):
    """A petiole seen at (x, y) at t = 0, carried along the belt, with its yaw 5°, at time t."""
    from app.perception.localize import CuttingObservation, WorldPoint

    wp = WorldPoint(np.array([x + BELT_SPEED * t, y, 0.2024]), np.diag([sigma**2, sigma**2, 1e-8]), PETIOLE, 0.9,
                    (0.0, 0.0), "fused", 49)
    return CuttingObservation(wp, math.radians(5.0), 0.02, None, t)


def test_a_cutting_the_jaws_pushed_aside_keeps_its_track_and_is_confirmed_afresh():
    tracker = Tracker(TrackerConfig(belt_speed_prior=BELT_SPEED))
    obs = _on_belt

    for k in range(10):  # the target, 10 frames a second
        tracker.update([obs(0.10, 0.32, k / 10)], k / 10)
    (target,) = [s.ident for s in tracker.tracks()]
    # The jaws push it 9 mm aside; one frame sees it there before the miss is known.
    tracker.update([obs(0.10, 0.329, 1.0)], 1.0)
    tracker.disturb(target)
    # As the arm rises it hides the pushed cutting for a frame and shows a neighbour 20 mm from where the
    # target was: the track, its gate wide, must not take the neighbour.
    tracker.update([obs(0.10, 0.34, 1.1)], 1.1)
    for k in range(12, 16):
        tracker.update([obs(0.10, 0.329, k / 10), obs(0.10, 0.34, k / 10)], k / 10)
        mine = {s.ident: s for s in tracker.tracks()}[target]
        assert mine.confirmed == (k >= 14)  # three fresh frames, then a target again
    assert mine.xy[1] == pytest.approx(0.329, abs=0.001)
    assert len(tracker.tracks()) == 2  # the neighbour's, and no third born on the pushed cutting


def test_a_frame_from_before_the_jaws_met_the_stem_does_not_settle_the_pushed_track():
    # The miss is known after a frame taken just before the jaws met the stem has been captured: processed after
    # the disturbance, that frame shows the cutting where it lay. The pushed cutting, seen 6.5 mm aside in the
    # frames after, is still the same track.
    tracker = Tracker(TrackerConfig(belt_speed_prior=BELT_SPEED))
    obs = _on_belt

    for k in range(10):
        tracker.update([obs(0.10, 0.32, k / 10)], k / 10)
    (target,) = [s.ident for s in tracker.tracks()]
    tracker.disturb(target, at=1.04)  # the jaws met the stem at 1.04 s, pushing it aside
    tracker.update([obs(0.10, 0.32, 1.0)], 1.0)  # taken at 1.0 s: where it lay
    assert not {s.ident: s for s in tracker.tracks()}[target].confirmed
    for k in range(11, 16):
        tracker.update([obs(0.10, 0.3265, k / 10)], k / 10)
    (mine,) = tracker.tracks()
    assert mine.ident == target and mine.confirmed and mine.xy[1] == pytest.approx(0.3265, abs=0.001)


def test_the_cut_end_is_refined_at_full_resolution_where_the_box_centre_is_a_millimetre_off(cam, T, cfg):
    # The detector places a stem end's box centre to about a pixel at its half resolution (a millimetre on the
    # belt); the depth follows the cut end one for one. Refined, the end lies within a fifth of a millimetre.
    rng = np.random.default_rng(11)
    rend = render.Renderer(cam, T, cfg.belt.height, seed=5)
    loc = Localizer(cam, T, LocalizerConfig(cfg.belt.height))
    raw, refined = [], []
    for k in range(8):
        frame, tr = _one(rend, rng, -0.04 + 0.02 * k, 0.31, rng.uniform(-math.pi, math.pi), k)
        d = np.array(tr.stem_end_px) - tr.petiole_px
        d /= np.linalg.norm(d)
        off = tuple(np.array(tr.stem_end_px) + rng.choice([-2.5, 2.5]) * d)  # 1.4 mm along the stem
        dets = [Det(PETIOLE, 0.9, tr.petiole_px), Det(STEM_END, 0.9, off)]
        along = np.array([math.cos(tr.yaw), math.sin(tr.yaw)])
        for rgb, out in ((None, raw), (frame.rgb, refined)):
            (obs,) = loc.observe(dets, frame.depth, 0.0, rgb)
            out.append(abs(float((obs.stem_end.xyz[:2] - tr.stem_end_xyz[:2]) @ along)))
    assert min(raw) > 1.0e-3 and max(refined) < 0.2e-3


def test_a_cut_end_under_a_neighbours_leaf_keeps_the_detectors_point():
    # Beyond the end the profile stays green (a leaf lies there): no clean end of a stem, no refinement.
    rgb = np.full((200, 200, 3), 50, np.uint8)
    rgb[95:106, 20:120] = (100, 150, 100)  # a stem along u, its cut end at u = 120
    assert abs(refine.cut_end(rgb, (40.0, 100.0), (118.0, 100.0))[0] - 119.5) < 0.3
    rgb[85:116, 121:180] = (88, 128, 108)  # a leaf just beyond it
    assert refine.cut_end(rgb, (40.0, 100.0), (118.0, 100.0)) is None


def test_the_twins_parts_cover_their_own_outline():
    # Drawn fat, every edge the twin shows would lie outside its truth (cv2's anti-aliased fill: 9 % here).
    square = np.array([[10.3, 10.3], [40.3, 10.3], [40.3, 40.3], [10.3, 40.3]])
    cover = render._coverage(square, (60, 60)).astype(float) / 255
    assert abs(cover.sum() - 30.0**2) < 0.025 * 30.0**2  # an edge within an eighth of a pixel
    assert cover[25, 10] == pytest.approx(0.2, abs=0.15) and cover[25, 40] == pytest.approx(0.8, abs=0.25)


def test_a_neighbours_stem_end_paired_in_some_frames_does_not_change_the_length():
    from app.perception.localize import CuttingObservation, WorldPoint

    rng = np.random.default_rng(3)
    tracker = Tracker(TrackerConfig(belt_speed_prior=0.05))
    lengths = []
    for k in range(20):
        pet = np.array([0.05 * k / 10, 0.32, 0.2024])
        yaw, length = (math.radians(25.0), 0.052) if k % 4 == 1 else (0.0, 0.040)  # a neighbour's end, 1 in 4
        end = pet + [length * math.cos(yaw), length * math.sin(yaw), 0.0] + rng.normal(0, 0.0002, 3) * [1, 1, 0]
        cov = np.diag([1e-7, 1e-7, 1e-8])
        p = WorldPoint(pet, cov, PETIOLE, 0.9, (0.0, 0.0), "fused", 49)
        e = WorldPoint(end, cov, STEM_END, 0.9, (0.0, 0.0), "fused", 49)
        tracker.update([CuttingObservation(p, yaw, 0.02, e, k / 10)], k / 10)
        (s,) = tracker.tracks()
        lengths.append((s.stem_length, s.stem_length_sigma))
    assert abs(lengths[-1][0] - 0.040) < 0.0002
    assert lengths[-1][1] < lengths[3][1] and lengths[-1][1] < 0.0003  # surer with every frame


def test_a_pixel_that_looks_above_the_stem_is_placed_on_its_axis_below(cam, T, cfg):
    # What the pixel sees lies h above the axis; off the camera's foot, placing it at the axis's height puts it
    # further out by h times its distance from the foot over the camera's height there (parallax).
    h = 0.0013
    axis = np.array([0.25, 0.35, cfg.belt.height + 0.0024])
    u, v = render.Renderer(cam, T, cfg.belt.height, seed=0).pixel(axis + [0.0, 0.0, h])[0]
    (seen,) = Localizer(cam, T, LocalizerConfig(cfg.belt.height, petiole_sight=h)).observe(
        [Det(PETIOLE, 0.9, (u, v))], None, 0.0)
    assert np.allclose(seen.petiole.xyz, axis, atol=1e-6)
    (low,) = Localizer(cam, T, LocalizerConfig(cfg.belt.height)).observe([Det(PETIOLE, 0.9, (u, v))], None, 0.0)
    low = low.petiole
    foot = T[:2, 3]
    assert np.allclose(low.xyz[:2] - axis[:2], h * (axis[:2] - foot) / (T[2, 3] - axis[2] - h), atol=1e-6)


def test_the_shipped_detectors_petioles_lie_where_the_jaws_close_across_the_pick_zone(cfg):
    # Cuttings across the belt, four to a frame along the pick zone (0.1-0.3 m from the camera's foot, all on one
    # side of it): the shipped detector's petioles, placed at the height its weights say its boxes look at, are not
    # carried downstream, as they are placed at the axis's height. (Across the belt, so that along x the detector
    # errs across the stem, far less than along it.)
    from app.perception import pipeline
    from app.sim import truth
    from app.usage import open_detector

    det = open_detector(None)
    assert det.petiole_sight > 0
    cam, T_cal = calibration.load_camera(), calibration.load_handeye().T_base_camera
    rend = render.Renderer(truth.CAMERA, truth.T_BASE_CAMERA, cfg.belt.height, seed=7)
    rng = np.random.default_rng(7)
    frames = []
    for k in range(10):
        placed = []
        for j, x in enumerate((0.10, 0.16, 0.22, 0.28)):
            c = cuttings.sample(rng)
            heading = (0.5 if (j + k) % 2 else -0.5) * math.pi + rng.normal(0, math.radians(4))
            xp, yp = x + rng.uniform(-0.01, 0.01), rng.uniform(0.30, 0.34)
            placed.append(cuttings.Placed(c, xp - c.petiole_u * math.cos(heading),
                                          yp - c.petiole_u * math.sin(heading), heading, ident=4 * k + j))
        frame, truths = rend.render(placed, rng)
        frames.append((frame, truths, det.detect(frame.rgb)))

    def x_errors(loc) -> np.ndarray:
        out = []
        for frame, truths, dets in frames:
            for o in loc.observe(dets, frame.depth, 0.0, frame.rgb):
                tr = min(truths, key=lambda t: np.linalg.norm(o.petiole.xyz[:2] - t.petiole_xyz[:2]))
                if np.linalg.norm(o.petiole.xyz[:2] - tr.petiole_xyz[:2]) < 0.005:
                    out.append(o.petiole.xyz[0] - tr.petiole_xyz[0])
        assert len(out) >= 30
        return np.array(out)

    at_sight = x_errors(pipeline.localizer(cfg, cam, T_cal, det))
    at_axis = x_errors(pipeline.localizer(cfg, cam, T_cal))
    assert abs(at_sight.mean()) <= 0.00025
    assert at_axis.mean() >= 0.0004
