"""python -m app bench localize: renderer → shipped detector → localiser → tracker against ground truth.

A belt at the given speed carries cuttings (ordered or disordered) through the camera's view; frames at
10 Hz. Keys: mean_abs_dx_mm, mean_abs_dy_mm, mean_abs_dz_mm (detections paired with the true petiole
within 10 mm), yaw_err_deg_median, id_switches (CLEAR MOT's: a cutting's confirmed track, kept while it lies
within 10 mm, predicted through frames without its detection, changing for another), false_tracks
(confirmed tracks that never follow a cutting in view), missed_cuttings (cuttings seen in ≥ 10 frames whose
track was never confirmed), prediction_err_mm_at_1s (every confirmed track predicted one second ahead
against the truth then, while the petiole is in view), frame_ms (median per frame of localiser + tracker,
after the detector); cut_end_err_mm_box and cut_end_err_mm_refined (median, p95: the cut end's error along
the stem, the detector's box centre and refined, on the same detections), stem_length_err_mm (the confirmed
tracks' petiole → cut end length when last seen); petiole_bias_mm (the signed mean of the petioles' x, y errors)
and petiole_sight_mm (the height above the stem's axis that the detector's petiole pixels look at beyond what its
weights say, weights_petiole_sight_mm, fitted over the view: placed too low, they err by an amount growing with
the distance from the camera's foot).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import time
from collections import defaultdict

import numpy as np

from app import calibration, config
from app.perception import pipeline
from app.sim import render, truth
from app.sim.world import World, WorldConfig


def _in_image(px: np.ndarray, cam: calibration.CameraInfo) -> bool:
    return bool(0 <= px[0] < cam.width and 0 <= px[1] < cam.height)


def _quantiles(values: list[float]) -> dict[str, float] | None:
    """Median and 95th percentile, in mm, of errors in m."""
    if not values:
        return None
    return {"median": 1000 * float(np.median(values)), "p95": 1000 * float(np.percentile(values, 95)),
            "n": len(values)}


def main(argv: list[str], config_path: str | None = None) -> int:
    p = argparse.ArgumentParser(prog="app bench localize")
    p.add_argument("--frames", type=int, default=500)
    p.add_argument("--belt-speed", type=float, default=None, help="m/s (default: the configured speed)")
    p.add_argument("--disordered", action="store_true")
    p.add_argument("--dense", action="store_true",
                   help="ordered, laid head to tail 8-16 cm petiole to petiole, not singulated")
    p.add_argument("--weights", default=None)
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args(argv)
    from app.usage import open_detector

    cfg = config.load(config_path)
    speed = cfg.belt.speed if args.belt_speed is None else args.belt_speed
    det = open_detector(args.weights)
    cam = calibration.load_camera()
    T = calibration.load_handeye().T_base_camera
    rate = 10.0
    # The feeding of the cell (the world's default spacing, or --dense), the view full.
    wc = WorldConfig(belt_speed=speed, disordered=args.disordered, feed_x=-0.40,
                     **({"feed_clear": None} if args.dense else {}))
    world = World(cfg, wc, np.random.default_rng(args.seed))
    world.set_belt(0.0, True)  # a belt that runs throughout: no cell stops it here
    world.prefill(0.40)
    world.feed(10_000)
    warm = 0.0
    # The twin's true camera draws; the localiser computes with the calibrated files.
    rend = render.Renderer(truth.CAMERA, truth.T_BASE_CAMERA, cfg.belt.height, seed=args.seed)
    loc = pipeline.localizer(cfg, cam, T, det)
    tracker = pipeline.tracker(dataclasses.replace(cfg, belt=dataclasses.replace(cfg.belt, speed=speed)))
    tracker.belt.command(0.0, True)
    rng = np.random.default_rng(args.seed + 1)
    errs, yaw_errs, chain_ms, pred_err = [], [], [], []
    signed: list[np.ndarray] = []
    sight: list[np.ndarray] = []
    end_errs: dict[bool, list[float]] = {False: [], True: []}
    length_errs: dict[int, float] = {}  # per cutting, its confirmed track's length error when last seen
    seen = defaultdict(int)
    assigned: dict[int, int] = {}  # per cutting, the confirmed track nearest it last
    owner: dict[int, int] = {}  # per cutting, its track by CLEAR MOT's rule
    switches = nearest_changes = 0
    switch_causes: dict[str, int] = defaultdict(int)
    shared_frames = 0
    track_hits: dict[int, int] = defaultdict(int)
    confirmed_tracks: set[int] = set()
    cutting_confirmed: set[int] = set()
    pending_pred: list[tuple[float, int, np.ndarray]] = []
    for k in range(args.frames):
        t = warm + k / rate
        world.advance(t)
        frame, truths = rend.render(world.truth(), rng, stamp=t, belt_offset=speed * t)
        truth_xy = {tr.ident: np.array(tr.petiole_xyz) for tr in truths}
        # Tracks against every cutting whose petiole is in view, the ones cut by the image edge included.
        on_view = {p.ident: p.petiole(cfg.belt.height) for p in world.on_belt}
        on_view = {i: xyz for i, xyz in on_view.items() if _in_image(rend.pixel(xyz[None])[0], cam)}
        dets = det.detect(frame.rgb)
        t0 = time.perf_counter()
        obs = loc.observe(dets, frame.depth, t, frame.rgb)
        tracks = tracker.update(obs, t)
        chain_ms.append((time.perf_counter() - t0) * 1e3)
        # The cut end along the stem against the truth, from the box centre and refined, on the same detections.
        ends = {tr.ident: (np.array(tr.stem_end_xyz[:2]), np.array([math.cos(tr.yaw), math.sin(tr.yaw)]))
                for tr in truths}
        for refined, got in ((False, loc.observe(dets, frame.depth, t)), (True, obs)):
            for o in got:
                if o.stem_end is None or not ends:
                    continue
                i = min(ends, key=lambda i: np.linalg.norm(o.stem_end.xyz[:2] - ends[i][0]))
                e = o.stem_end.xyz[:2] - ends[i][0]
                if np.linalg.norm(e) < 0.010:
                    end_errs[refined].append(abs(float(e @ ends[i][1])))
        for tr in truths:
            seen[tr.ident] += 1
        for o in obs:
            if not truths:
                break
            d = {i: np.linalg.norm(o.petiole.xyz[:2] - xy[:2]) for i, xy in truth_xy.items()}
            i = min(d, key=d.get)
            if d[i] < 0.010:
                errs.append(np.abs(o.petiole.xyz - truth_xy[i]))
                signed.append(o.petiole.xyz[:2] - truth_xy[i][:2])
                # The way a point seen above the stem's axis would lie off it, placed at the axis's height: away
                # from the camera's foot, by its height times this
                sight.append((truth_xy[i][:2] - T[:2, 3]) / (T[2, 3] - truth_xy[i][2]))
                if math.isfinite(o.yaw):
                    tr_yaw = next(x.yaw for x in truths if x.ident == i)
                    yaw_errs.append(abs(math.degrees(math.atan2(math.sin(o.yaw - tr_yaw), math.cos(o.yaw - tr_yaw)))))
        near: dict[int, list[tuple[float, int]]] = defaultdict(list)  # per cutting, the tracks within 10 mm
        for s in tracks:
            if s.confirmed and not s.misses:
                for i, xyz in on_view.items():
                    d = float(np.linalg.norm(s.xy - xyz[:2]))
                    if d < 0.010:
                        near[i].append((d, s.ident))
        shared_frames += any(len(n) > 1 for n in near.values())
        # CLEAR MOT: a cutting keeps its track while that track still lies within 10 mm of it, predicted through a
        # frame without its detection (misses > 0: the tracker holds the same identity); a switch is its track
        # changing for another.
        held = {s.ident: s.xy for s in tracks if s.confirmed}
        for i, cands in near.items():
            if i in owner and owner[i] in held and np.linalg.norm(held[owner[i]] - on_view[i][:2]) < 0.010:
                continue
            if i in owner:
                switches += 1
                # why the cutting's track gave way: deleted (lost), or still held but more than 10 mm off the
                # petiole (drifted, toward another it was confused with)
                switch_causes["drifted" if owner[i] in held else "lost"] += 1
            owner[i] = min(cands)[1]
        for s in tracks:
            if not s.confirmed or s.misses:
                continue
            confirmed_tracks.add(s.ident)
            d = {i: np.linalg.norm(s.xy - xy[:2]) for i, xy in on_view.items()}
            if d:
                i = min(d, key=d.get)
                if d[i] < 0.010:
                    track_hits[s.ident] += 1
                    cutting_confirmed.add(i)
                    if i in assigned and assigned[i] != s.ident:
                        nearest_changes += 1
                    assigned[i] = s.ident
                    tr = next((x for x in truths if x.ident == i), None)
                    if tr is not None and math.isfinite(s.stem_length):
                        true_len = float(np.linalg.norm(np.subtract(tr.stem_end_xyz[:2], tr.petiole_xyz[:2])))
                        length_errs[i] = abs(s.stem_length - true_len)
                    pending_pred.append((round(t + 1.0, 6), i, tracker.predict(s.ident, t + 1.0).xy))
        for _, i, xy in [x for x in pending_pred if x[0] == round(t, 6)]:
            if i in on_view:
                pred_err.append(float(np.linalg.norm(xy - on_view[i][:2])))
        pending_pred = [x for x in pending_pred if x[0] > round(t, 6)]
    errs = np.array(errs).reshape(-1, 3)
    e_xy, g_xy = np.array(signed).reshape(-1, 2), np.array(sight).reshape(-1, 2)
    gg = float((g_xy * g_xy).sum())
    out = {
        "mean_abs_dx_mm": 1000 * float(errs[:, 0].mean()) if len(errs) else None,
        "mean_abs_dy_mm": 1000 * float(errs[:, 1].mean()) if len(errs) else None,
        "mean_abs_dz_mm": 1000 * float(errs[:, 2].mean()) if len(errs) else None,
        # the signed mean (x, y), and the height above the stem's axis (least squares over the view) of what the
        # detector's petiole pixels look at, which placing them at the axis's height turns into an error growing
        # with the distance from the camera's foot
        "petiole_bias_mm": (1000 * e_xy.mean(axis=0)).round(3).tolist() if len(e_xy) else None,
        "petiole_sight_mm": 1000 * float((e_xy * g_xy).sum()) / gg if gg > 0 else None,
        "weights_petiole_sight_mm": 1000 * det.petiole_sight,
        "yaw_err_deg_median": statistics.median(yaw_errs) if yaw_errs else None,
        "id_switches": switches,
        "id_switches_by_cause": dict(switch_causes),
        # the cutting's nearest confirmed track changing (what id_switches counted before #33): two tracks near one
        # petiole alternate as nearest from frame to frame
        "nearest_track_changes": nearest_changes,
        "false_tracks": len([i for i in confirmed_tracks if track_hits[i] == 0]),
        "missed_cuttings": len([i for i, n in seen.items() if n >= 10 and i not in cutting_confirmed]),
        "prediction_err_mm_at_1s": 1000 * statistics.mean(pred_err) if pred_err else None,
        "frame_ms": statistics.median(chain_ms),
        "frames": args.frames, "cuttings_seen": len(seen), "belt_speed": speed, "disordered": args.disordered,
        "dense": args.dense,
        # frames in which a cutting had more than one confirmed track within 10 mm of its petiole (where the
        # nearest of them changing counts as a switch)
        "frames_with_shared_cuttings": shared_frames,
        "detections_paired": int(len(errs)),
        # |error| of the cut end along the stem per paired stem end: the detector's box centre, and refined at full
        # resolution (app.perception.refine), on the same frames; and the tracks' petiole → cut end lengths.
        "cut_end_err_mm_box": _quantiles(end_errs[False]),
        "cut_end_err_mm_refined": _quantiles(end_errs[True]),
        "stem_length_err_mm": _quantiles(list(length_errs.values())),
    }
    print(json.dumps(out))
    return 0
