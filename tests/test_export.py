"""From recordings to better weights: a cell's frames exported for labelling, the corrections imported back, a
fine-tune trained on them and judged against the weights on the cell before it may replace them."""

import csv
import json
import shutil
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from app import calibration, cli, config
from app.record import export, labels
from app.record.recorder import RecordingSettings, for_cell
from app.sim import cell as sim_cell
from models import compare, weights
from models.__main__ import main as models_main
from models.val import box_iou

NAMES = ["petiole", "stem_end"]


@pytest.fixture(scope="module")
def cfg():
    return config.load()


@pytest.fixture(scope="module")
def missed_run(cfg, tmp_path_factory, recorded_twin):
    """Two cuttings of the twin under the shipped detector, recorded: the jaws push the first aside at its first
    grasp (a miss), the cell goes for it again and sticks it, then the next."""
    tmp = tmp_path_factory.mktemp("export")
    path = tmp / "line.mcap"
    sc = sim_cell.SimConfig(cuttings=2, seed=4, nudge_probability=1.0, unfit=0.0)
    with recorded_twin(cfg, path, cli.open_detector(None), sc, tmp / "work") as run:
        run.start()
        while not run.cycle.records and run.t < 30.0:
            run.step()
        run.world.wc = replace(run.world.wc, nudge_probability=0.0)
        while len(run.cycle.records) < 2 and run.t < 60.0:
            run.step()
    records = [r for r in run.cycle.records]
    assert [r.outcome for r in records][:1] == ["missed"]
    return path, records


def _boxes(label_file: Path, w: int, h: int) -> list[tuple[int, np.ndarray]]:
    out = []
    for line in label_file.read_text().splitlines():
        c, cx, cy, bw, bh = (float(v) for v in line.split())
        out.append((int(c), np.array([(cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h])))
    return out


def _tree(root: Path, skip: tuple[str, ...] = ()) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name not in skip}


def test_exported_labels_are_the_detectors_boxes_and_equal_the_truth_where_it_was_right(missed_run, tmp_path,
                                                                                         capsys):
    path, _ = missed_run
    det, tru = tmp_path / "det", tmp_path / "truth"
    assert cli.main(["record", "export", str(path), "--out", str(det), "--select", "every:4"]) == 0
    assert cli.main(["record", "export", str(path), "--out", str(tru), "--select", "every:4", "--labels", "truth"]) == 0
    assert "cvat.zip" in capsys.readouterr().out
    spec = (det / "data.yaml").read_text()
    assert "petiole" in spec and spec.index("petiole") < spec.index("stem_end")
    cam = calibration.load_camera()
    right = wrong = 0
    for lab in sorted((det / "labels").rglob("*.txt")):
        truth = _boxes(tru / lab.relative_to(det), cam.width, cam.height)
        for cls, box in _boxes(lab, cam.width, cam.height):
            same = [t for c, t in truth if c == cls]
            iou = box_iou(box[None], np.array(same)).max() if same else 0.0
            if iou >= 0.5:  # the detector was right here: its label is the truth's box to a few pixels
                right += 1
                nearest = same[int(box_iou(box[None], np.array(same)).argmax())]
                assert np.abs(box - nearest).max() < 12
            else:
                wrong += 1
    assert right > 10 and right > 3 * wrong  # on the singulated feed at 0.10 m/s: 25 right, 7 wrong
    rows = list(csv.DictReader((det / "sources.csv").open()))
    assert len(rows) == len(list((det / "images").rglob("*.png")))
    first = rows[0]
    assert Path(first["recording"]) == path.resolve() and first["seq"] == "0" and first["reasons"] == "every 4"
    assert (det / first["image"]).is_file()
    assert {r["split"] for r in rows} == {"train", "val"}


def test_missed_finds_the_frames_of_every_recorded_miss(missed_run, tmp_path):
    path, records = missed_run
    out = tmp_path / "missed"
    assert cli.main(["record", "export", str(path), "--out", str(out), "--select", "missed"]) == 0
    rows = list(csv.DictReader((out / "sources.csv").open()))
    misses = [r for r in records if r.outcome == "missed"]
    assert misses
    for m in misses:
        mine = [r for r in rows if r["outcome"] == "missed" and r["tracks"] == str(m.track)]
        assert mine, f"no frame of the miss of track {m.track}"
        assert all(m.t_grasp - export.AROUND_S - 1e-6 <= float(r["time_s"]) <= m.t_grasp + export.MISS_AFTER_S
                   for r in mine)
    # the same cutting a frame later is dropped: fewer frames than were chosen, their reasons kept
    assert len(rows) < len(export.choose(export.read_events(path), export.Selection("missed")))


def test_the_cvat_archive_imports_back_into_the_yolo_layout_unchanged(missed_run, tmp_path, capsys):
    path, _ = missed_run
    out = tmp_path / "set"
    assert cli.main(["record", "export", str(path), "--out", str(out), "--select", "every:6"]) == 0
    with zipfile.ZipFile(out / "cvat.zip") as z:
        names = set(z.namelist())
        assert {"obj.names", "obj.data", "train.txt", "valid.txt"} <= names
        assert z.read("obj.names").decode().split() == NAMES
    again = tmp_path / "again"
    assert cli.main(["record", "import-labels", str(out / "cvat.zip"), "--into", str(again)]) == 0
    assert _tree(again) == _tree(out, skip=("sources.csv", "cvat.zip"))
    # into the export's own folder, unchanged, nothing is rewritten
    before = _tree(out)
    capsys.readouterr()
    assert cli.main(["record", "import-labels", str(out / "cvat.zip"), "--into", str(out)]) == 0
    assert _tree(out) == before and "0 label file(s) written" in capsys.readouterr().out


def test_corrections_made_in_cvat_replace_the_labels_by_class_name(missed_run, tmp_path):
    path, _ = missed_run
    out = tmp_path / "set"
    assert cli.main(["record", "export", str(path), "--out", str(out), "--select", "every:6"]) == 0
    # The person's CVAT project lists the labels the other way round, and one box was moved.
    src = zipfile.ZipFile(out / "cvat.zip")
    txts = sorted(n for n in src.namelist() if n.endswith(".txt") and "/" in n)
    edited = next(n for n in txts if src.read(n).strip())
    corrected = tmp_path / "corrected.zip"
    with zipfile.ZipFile(corrected, "w") as z:
        for n in src.namelist():
            data = src.read(n)
            if n == "obj.names":
                data = b"stem_end\npetiole\n"
            elif n.endswith(".txt") and "/" in n:
                lines = [line.split() for line in data.decode().splitlines()]
                lines = [[str(1 - int(c)), *rest] for c, *rest in lines]  # ids of the reversed names
                if n == edited:
                    lines[0][1] = "0.500000"
                data = "".join(" ".join(x) + "\n" for x in lines).encode()
            z.writestr(n, data)
    before = _tree(out)
    assert labels.import_labels(corrected, out, NAMES)["changed"] == 1
    after = _tree(out)
    changed = [k for k in before if before[k] != after[k]]
    assert changed == [f"labels/{'val' if 'valid' in edited else 'train'}/{Path(edited).stem}.txt"]
    new = after[changed[0]].decode().splitlines()
    old = before[changed[0]].decode().splitlines()
    assert new[0].split()[0] == old[0].split()[0] and new[0].split()[1] == "0.500000" and new[1:] == old[1:]


@pytest.mark.parametrize("argv, message", [
    (["--select", "sometimes"], "all, uncertain, missed or every:N"),
    (["--select", "every:0"], "every:N"),
    (["--labels", "truth"], "no twin's truth"),
    (["--max", "0"], "at least 1"),
])
def test_bad_export_input_is_one_line(tmp_path, argv, message, capsys, cfg):
    path = tmp_path / "line.mcap"
    rec = for_cell(path, cfg, cli.DEFAULT_WEIGHTS, calibration.DEFAULT_CAMERA, calibration.DEFAULT_HANDEYE)
    from app.perception.frame import Frame

    rec.frame(Frame(np.zeros((1024, 1280, 3), np.uint8), np.zeros((1024, 1280), np.uint16), 0.0, 0))
    rec.close()
    assert cli.main(["record", "export", str(path), "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_an_export_never_writes_into_a_folder_with_files(missed_run, tmp_path, capsys):
    path, _ = missed_run
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("a grower's")
    assert cli.main(["record", "export", str(path), "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err and _tree(out) == {"notes.txt": b"a grower's"}
    assert cli.main(["record", "export", str(tmp_path / "none.mcap"), "--out", str(tmp_path / "x")]) == 2
    assert "none.mcap" in capsys.readouterr().err


def test_labels_in_folders_below_the_subset_and_broken_members(missed_run, tmp_path, capsys):
    path, _ = missed_run
    out = tmp_path / "set"
    assert cli.main(["record", "export", str(path), "--out", str(out), "--select", "every:6"]) == 0
    src = zipfile.ZipFile(out / "cvat.zip")
    nested = tmp_path / "nested.zip"
    with zipfile.ZipFile(nested, "w") as z:
        for n in src.namelist():
            data = src.read(n)
            if n.endswith(".txt") and "/" in n:
                data = b""  # every box deleted, in a folder CVAT kept below the subset
                n = n.replace("_data/", "_data/line/")
            z.writestr(n, data)
    written = labels.import_labels(nested, out, NAMES)["changed"]
    assert written == sum(1 for f in (out / "labels").rglob("*.txt") if f.read_text() == "") > 0
    evil = tmp_path / "evil.zip"
    with zipfile.ZipFile(evil, "w") as z:
        z.writestr("obj.names", "petiole\nstem_end\n")
        z.writestr("obj_train_data/../../x.txt", "0 0.5 0.5 0.1 0.1\n")
    capsys.readouterr()
    assert cli.main(["record", "import-labels", str(evil), "--into", str(out)]) == 2
    assert "outside the archive" in capsys.readouterr().err
    broken = tmp_path / "broken.zip"
    raw = bytearray((out / "cvat.zip").read_bytes())
    info = next(i for i in src.infolist() if i.filename.endswith(".txt") and "/" in i.filename and i.file_size)
    name_len, extra_len = (int.from_bytes(raw[info.header_offset + k: info.header_offset + k + 2], "little")
                           for k in (26, 28))
    at = info.header_offset + 30 + name_len + extra_len  # the label's first byte, stored: its checksum now fails
    raw[at] ^= 1
    broken.write_bytes(bytes(raw))
    assert cli.main(["record", "import-labels", str(broken), "--into", str(out)]) == 2
    err = capsys.readouterr().err
    assert "cannot be read" in err and err.count("\n") == 1


def test_an_archive_with_a_label_the_detector_lacks_is_refused(tmp_path, capsys):
    bad = tmp_path / "bad.zip"
    with zipfile.ZipFile(bad, "w") as z:
        z.writestr("obj.names", "petiole\nflower\n")
        z.writestr("obj_train_data/a.txt", "1 0.5 0.5 0.1 0.1\n")
    assert cli.main(["record", "import-labels", str(bad), "--into", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert "'flower'" in err and err.count("\n") == 1
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    assert cli.main(["record", "import-labels", str(tmp_path / "junk.zip"), "--into", str(tmp_path / "d")]) == 2
    assert "not a zip" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_compare_says_which_figures_got_worse():
    a = {"classes": {"petiole": {"map50": 0.9, "map50_95": 0.6, "precision": 0.9, "recall": 0.9}},
         compare.ERROR: 1.0, "images": 3}
    same = json.loads(json.dumps(a))
    assert compare.worse(a, same, 0.02, 0.5) == []
    b = json.loads(json.dumps(a))
    b["classes"]["petiole"]["recall"] = 0.85
    b[compare.ERROR] = 1.6
    why = compare.worse(a, b, 0.02, 0.5)
    assert len(why) == 2 and "petiole R" in why[0] and "centre error" in why[1]
    b[compare.ERROR] = None
    assert "none found" in compare.worse(a, b, 0.1, 0.5)[-1]


def test_the_loop_runs_end_to_end(missed_run, tmp_path, capsys):
    """Export, correct in CVAT (here: the archive as it is), import, fine-tune, and the gate."""
    path, _ = missed_run
    out = tmp_path / "set"
    assert cli.main(["record", "export", str(path), "--out", str(out), "--select", "every:8"]) == 0
    assert cli.main(["record", "import-labels", str(out / "cvat.zip"), "--into", str(out)]) == 0
    runs = tmp_path / "runs"
    assert models_main(["train", "--data", str(out / "data.yaml"), "--weights", str(cli.DEFAULT_WEIGHTS),
                        "--epochs", "1", "--batch", "2", "--img", "64", "--val-max", "1", "--out", str(runs)]) == 0
    capsys.readouterr()
    # the fine-tune centres its petioles where the shipped network did: the localiser places them as before
    assert weights.load(runs / "last.pt")[1].petiole_sight == weights.load(cli.DEFAULT_WEIGHTS)[1].petiole_sight > 0
    gate = ["compare", "--data", str(out / "data.yaml"), "--split", "all", "--json", "--weights"]
    assert models_main([*gate, str(cli.DEFAULT_WEIGHTS), str(cli.DEFAULT_WEIGHTS)]) == 0
    same = json.loads(capsys.readouterr().out)
    assert same["b_worse"] == [] and same["A"]["classes"] == same["B"]["classes"]
    code = models_main([*gate, str(cli.DEFAULT_WEIGHTS), str(runs / "last.pt")])
    res = json.loads(capsys.readouterr().out)
    assert code == (1 if res["b_worse"] else 0)
    assert set(res["A"]["classes"]) == set(NAMES) and res["A"]["images"] == len(list((out / "images").rglob("*.png")))


def test_training_refuses_classes_not_the_detectors(missed_run, tmp_path, capsys):
    path, _ = missed_run
    out = tmp_path / "set"
    assert cli.main(["record", "export", str(path), "--out", str(out), "--select", "every:10"]) == 0
    spec = out / "data.yaml"
    spec.write_text(spec.read_text().replace("- petiole\n- stem_end", "- stem_end\n- petiole"))
    capsys.readouterr()
    assert models_main(["train", "--data", str(spec), "--epochs", "1", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "['stem_end', 'petiole']" in err and "in that order" in err and err.count("\n") == 1
    assert not (tmp_path / "r").exists()


def test_a_copied_export_still_trains_where_it_lies(missed_run, tmp_path):
    path, _ = missed_run
    out = tmp_path / "set"
    assert cli.main(["record", "export", str(path), "--out", str(out), "--select", "every:10"]) == 0
    moved = tmp_path / "elsewhere"
    shutil.copytree(out, moved)
    from models.data import read_spec, scan

    spec = read_spec(moved / "data.yaml")
    assert spec.root == moved.resolve() and spec.names == NAMES
    assert scan(spec.train, 2) and scan(spec.val, 2)


def test_another_variety_differs_in_leaf_colour_and_stem_thickness_only():
    from app.sim import cuttings

    paper = cuttings.sample(np.random.default_rng(1))
    bronze = cuttings.sample(np.random.default_rng(1), variety=cuttings.Variety((150.0, 120.0, 90.0), 1.6))
    assert bronze.length == paper.length and bronze.petiole_u == paper.petiole_u
    assert bronze.stem_major == pytest.approx(1.6 * paper.stem_major)
    leaf = lambda c: np.array(next(p.color for p in c.parts if p.kind == "leaf"))  # noqa: E731
    assert leaf(bronze)[0] > leaf(bronze)[1] and leaf(paper)[0] < leaf(paper)[1]


@pytest.mark.parametrize("argv, message", [
    (["--leaf-rgb", "1,2"], "three values"),
    (["--leaf-rgb", "red"], "three numbers"),
    (["--stem-scale", "5"], "stem thickness"),
])
def test_a_variety_the_twin_cannot_make_is_one_line(argv, message, tmp_path, capsys):
    assert cli.main(["sim", "dataset", "--out", str(tmp_path / "d"), "--n", "1", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def _track(ident, xy, misses, confirmed):
    from types import SimpleNamespace

    return SimpleNamespace(ident=ident, stamp=0.0, xy=np.array(xy), velocity=np.zeros(2), yaw=0.0, yaw_sigma=0.1,
                           cov=np.eye(4), hits=3, misses=misses, confirmed=confirmed, z=0.0, stem_length=0.04)


def test_uncertain_takes_unsure_detections_missed_tracks_and_refused_cuttings(cfg, tmp_path):
    from app.perception.detector import Detection
    from app.sim import render, scenes

    cam, he = calibration.load_camera(), calibration.load_handeye()
    t, axis = he.T_base_camera[:3, 3], he.T_base_camera[:3, 2]
    view = (t + axis * (cfg.belt.height - t[2]) / axis[2])[:2]
    rend = render.Renderer(cam, he.T_base_camera, cfg.belt.height, seed=0)
    rng = np.random.default_rng(5)
    path = tmp_path / "line.mcap"
    rec = for_cell(path, cfg, cli.DEFAULT_WEIGHTS, calibration.DEFAULT_CAMERA, calibration.DEFAULT_HANDEYE,
                   RecordingSettings(frame_queue=16))
    box = (600.0, 500.0, 640.0, 540.0)
    for k in range(6):  # six frames 0.5 s apart, each another scene
        stamp = 0.5 * k
        frame, _ = rend.render(scenes.scene(rng, tuple(view), (0.3, 0.14)), rng, stamp=stamp, seq=k,
                               belt_offset=float(rng.uniform(0, 1)))
        rec.frame(frame)
        rec.detections(stamp, k, [Detection(0, "petiole", 0.3 if k == 1 else 0.9, box, (620.0, 520.0))])
        tracks = [_track(7, view, 1 if k == 3 else 0, True)] + ([_track(9, view, 0, False)] if k == 4 else [])
        rec.tracks(stamp, tracks)
    rec.cutting(2.5, {"track": 11, "outcome": "rejected", "reason": "short"})
    rec.close()
    assert rec.frames_dropped == 0
    out = tmp_path / "uncertain"
    assert cli.main(["record", "export", str(path), "--out", str(out)]) == 0
    rows = {int(r["seq"]): r for r in csv.DictReader((out / "sources.csv").open())}
    assert sorted(rows) == [1, 3, 4, 5]
    assert rows[1]["reasons"] == "unsure detection"
    assert rows[3]["reasons"] == "graded out: short; track missed" and rows[3]["tracks"] == "7 11"
    assert rows[4]["reasons"] == "graded out: short; track never confirmed"
    assert rows[5]["outcome"] == "rejected"


def test_export_with_other_weights_labels_with_their_boxes_and_max_spreads_the_frames(missed_run, tmp_path):
    path, _ = missed_run
    rec, again = tmp_path / "recorded", tmp_path / "rerun"
    assert cli.main(["record", "export", str(path), "--out", str(rec), "--select", "all", "--max", "4"]) == 0
    assert cli.main(["record", "export", str(path), "--out", str(again), "--select", "all", "--max", "4",
                     "--weights", str(cli.DEFAULT_WEIGHTS)]) == 0
    # The weights the cell ran with, on the lossless frames it recorded: the very boxes it recorded.
    a, b = _tree(rec / "labels"), _tree(again / "labels")
    common = set(a) & set(b)
    assert len(common) >= 2 and all(a[k] == b[k] for k in common) and any(a[k] for k in common)
    seqs = [int(r["seq"]) for r in csv.DictReader((rec / "sources.csv").open())]
    frames = sorted(export.read_events(path).detections)
    assert seqs == [frames[int(i)] for i in np.linspace(0, len(frames) - 1, 4).round()]
