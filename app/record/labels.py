"""`python -m app record import-labels CVAT.zip --into DIR`: labels corrected in CVAT back into the YOLO layout.

The archive is CVAT's "YOLO 1.1" export (obj.names, obj_<subset>_data/NAME.txt, images optional). Its class
names are matched to the detector's by name, so a CVAT project whose labels were made in another order still
gives the detector's ids; a name the detector does not know is refused. Into an export's folder (one with a
data.yaml) the labels replace those of the same images; into a new folder the archive's images and labels
become the whole layout. Every label is checked before any file is written, and each file is replaced whole.
"""

from __future__ import annotations

import tempfile
import zipfile
import zlib
from pathlib import Path, PurePosixPath

from app.files import write_atomic
from app.record.export import ExportError, check_out, finish

SUBSETS = {"train": "train", "valid": "val"}  # CVAT's subset names → the layout's split folders
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


def _read(z: zipfile.ZipFile, member: str) -> bytes:
    try:
        return z.read(member)
    except (zipfile.BadZipFile, zlib.error, RuntimeError, NotImplementedError, OSError) as e:
        # a bad checksum, broken or encrypted data, a compression zipfile lacks
        raise ExportError(f"{z.filename}: {member} cannot be read ({e}); export the task from CVAT again") from None


def _lines(z: zipfile.ZipFile, member: str, ids: dict[int, int], nc: int) -> list[str]:
    from models.data import DatasetError, parse_labels

    try:
        rows = parse_labels(_read(z, member).decode("utf-8"), member, nc)
    except UnicodeDecodeError:
        raise ExportError(f"{member}: not UTF-8 text; a label file is lines 'class cx cy w h'") from None
    except DatasetError as e:
        raise ExportError(str(e)) from None
    # 6 decimals, as the export writes them: a label read and written again is the same text
    return [f"{ids[int(c)]} {x:.6f} {y:.6f} {w:.6f} {h:.6f}" for c, x, y, w, h in rows.tolist()]


def read_archive(path: Path, names: list[str]) -> dict[str, tuple[str, list[str], str | None]]:
    """Per image stem: (split, label lines in the detector's ids, the image's member or None)."""
    try:
        z = zipfile.ZipFile(path)
    except FileNotFoundError:
        raise ExportError(f"{path}: no such file") from None
    except (zipfile.BadZipFile, OSError) as e:
        raise ExportError(f"{path}: not a zip archive ({e}); export the task from CVAT as 'YOLO 1.1'") from None
    with z:
        members = z.namelist()
        if "obj.names" not in members:
            raise ExportError(f"{path}: no obj.names: not CVAT's 'YOLO 1.1' format; export the task again as that")
        theirs = [n.strip() for n in _read(z, "obj.names").decode("utf-8", "replace").splitlines() if n.strip()]
        if not theirs:
            raise ExportError(f"{path}: obj.names lists no labels; export the task from CVAT again")
        unknown = [n for n in theirs if n not in names]
        if unknown:
            raise ExportError(f"{path}: label {unknown[0]!r} is not one of the detector's classes "
                              f"({', '.join(names)}); rename it in CVAT or delete its boxes")
        ids = {i: names.index(n) for i, n in enumerate(theirs)}
        found: dict[str, tuple[str, list[str], str | None]] = {}
        images: dict[tuple[str, str], str] = {}
        for m in members:
            p = PurePosixPath(m)
            if m.endswith("/") or not p.parts or not p.parts[0].startswith("obj_") or not p.parts[0].endswith("_data"):
                continue
            if p.is_absolute() or ".." in p.parts:
                raise ExportError(f"{path}: member {m!r} points outside the archive; refused")
            sub = p.parts[0][4:-5]  # obj_<subset>_data/, and any folders CVAT kept below it
            if sub not in SUBSETS:
                raise ExportError(f"{path}: subset {sub!r} ({m}); CVAT's YOLO subsets are train and valid")
            if p.suffix.lower() in IMAGE_SUFFIXES:
                images[(sub, p.stem)] = m
            elif p.suffix.lower() == ".txt":
                if p.stem in found:
                    raise ExportError(f"{path}: {p.stem} is labelled twice ({m})")
                found[p.stem] = (SUBSETS[sub], _lines(z, m, ids, len(theirs)), None)
        for stem, (split, lines, _) in found.items():
            sub = next(k for k, v in SUBSETS.items() if v == split)
            found[stem] = (split, lines, images.get((sub, stem)))
        if not found:
            raise ExportError(f"{path}: no label files (obj_train_data/NAME.txt): nothing to import")
    return found


def import_labels(archive: Path, into: Path, names: list[str]) -> dict:
    """Labels of `archive` into the layout `into`; the counts (changed, unchanged, images left as they were)."""
    found = read_archive(archive, names)
    if (into / "data.yaml").is_file():
        for split in ("train", "val"):
            if (into / "images" / split).is_dir() and not (into / "labels" / split).is_dir():
                raise ExportError(f"{into}: images/{split} without labels/{split}: not an export's folder")
        where: dict[str, Path] = {}
        for split in ("train", "val"):
            d = into / "images" / split
            for p in sorted(d.iterdir()) if d.is_dir() else []:
                if p.suffix.lower() in IMAGE_SUFFIXES:
                    where[p.stem] = into / "labels" / split / f"{p.stem}.txt"
        missing = [s for s in found if s not in where]
        if missing:
            raise ExportError(f"{archive}: {len(missing)} labelled image(s) not in {into}, {missing[0]} the first; "
                              "import into the folder the images were exported to")
        changed = unchanged = 0
        for stem, (_, lines, _) in found.items():
            text = "".join(f"{x}\n" for x in lines)
            dst = where[stem]
            if dst.is_file() and dst.read_text(encoding="utf-8") == text:
                unchanged += 1
                continue
            write_atomic(dst, text)
            changed += 1
        return {"into": str(into), "changed": changed, "unchanged": unchanged,
                "not_in_archive": len(where) - len(found)}
    check_out(into, "--into")
    without = [s for s, (_, _, img) in found.items() if img is None]
    if without:
        raise ExportError(f"{archive}: no image for {without[0]} (and {len(without) - 1} more); a new folder needs "
                          "the images: export from CVAT with 'Save images', or import into the export's folder")
    into.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{into.name}.", dir=into.parent))
    try:
        import yaml

        with zipfile.ZipFile(archive) as z:
            for split in ("train", "val"):
                (tmp / "images" / split).mkdir(parents=True)
                (tmp / "labels" / split).mkdir(parents=True)
            for stem, (split, lines, img) in found.items():
                (tmp / "images" / split / PurePosixPath(img).name).write_bytes(_read(z, img))
                (tmp / "labels" / split / f"{stem}.txt").write_text("".join(f"{x}\n" for x in lines))
        (tmp / "data.yaml").write_text(yaml.safe_dump({"path": ".", "train": "images/train", "val": "images/val",
                                                        "nc": len(names), "names": list(names)}, sort_keys=False))
        finish(tmp, into)
    except BaseException:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)  # this import's own temporary folder, nothing else
        raise
    return {"into": str(into), "changed": len(found), "unchanged": 0, "not_in_archive": 0}
