"""python -m models …: import a yolov5 checkpoint into our weights file, export our weights to ONNX.

  python -m models import best.pt detector.pt [--input-shape H W]
  python -m models export detector.pt --onnx detector.onnx [--opset 17]
  python -m models train --data data.yaml [--img 320] [--epochs 30] [--weights init.pt] [--resume]
  python -m models val [--weights W] --data data.yaml [--json] [--plot pr.png]
  python -m models compare --data data.yaml --weights A.pt B.pt [--json]   (exit 1: B worse than A)

Bad input gives one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from app.usage import OneLineParser, UsageError
from models import processing, runtime, weights
from models.yolov5_import import import_checkpoint


def _parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="models", description="YOLOv5 detector: checkpoint import and ONNX export")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=OneLineParser)
    s = sub.add_parser("import", help="a yolov5 train.py checkpoint (.pt) → our weights file")
    s.add_argument("src")
    s.add_argument("out")
    s.add_argument("--input-shape", nargs=2, type=int, metavar=("H", "W"),
                   help="the letterbox input every backend will use (default: the camera's frame fitted to the "
                        f"checkpoint's training size, {processing.DEFAULT_INPUT_HW} for 640)")
    s = sub.add_parser("export", help="our weights file → ONNX (decode included, fixed input shape)")
    s.add_argument("weights")
    s.add_argument("--onnx", required=True, metavar="OUT.onnx")
    s.add_argument("--opset", type=int, default=runtime.DEFAULT_OPSET)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("train", "val", "compare"):
        from models import compare, train, val
        from models.data import DatasetError

        try:
            return {"train": train.main, "val": val.main, "compare": compare.main}[argv[0]](argv[1:])
        except (DatasetError, ValueError) as e:  # WeightsError is a ValueError
            print(f"models {argv[0]}: {str(e).splitlines()[0]}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print(f"models {argv[0]}: interrupted; `--resume` continues from the last checkpoint", file=sys.stderr)
            return 130
    try:
        args = _parser().parse_args(argv)
        if args.cmd == "import":
            model, names, imgsz = import_checkpoint(args.src)
            input_hw = tuple(args.input_shape) if args.input_shape else \
                processing.DEFAULT_INPUT_HW if imgsz is None else processing.fit_shape(processing.CAMERA_WH, imgsz)
            if input_hw != processing.DEFAULT_INPUT_HW:
                how = "as asked" if args.input_shape else f"from the checkpoint's training size {imgsz}"
                print(f"models import: warning: input {input_hw[1]}×{input_hw[0]} (w×h, {how}) is not the camera's "
                      f"letterbox {processing.DEFAULT_INPUT_HW[1]}×{processing.DEFAULT_INPUT_HW[0]}: the frames "
                      "are scaled otherwise than the weights were trained and checked at; --input-shape "
                      f"{processing.DEFAULT_INPUT_HW[0]} {processing.DEFAULT_INPUT_HW[1]} sets it", file=sys.stderr)
            meta = weights.meta_of(model, names, input_hw, f"yolov5 checkpoint {args.src}")
            weights.save(args.out, model, meta)
            print(f"{args.out}: {model.nc} classes {names}, input {meta.input_hw[1]}×{meta.input_hw[0]} (w×h)")
        else:
            model, meta = weights.load(args.weights)
            runtime.export_onnx(model, meta, args.onnx, args.opset)
            print(f"{args.onnx}: opset {args.opset}, input 1×3×{meta.input_hw[0]}×{meta.input_hw[1]}")
        return 0
    except (UsageError, ValueError) as e:  # CheckpointError and WeightsError are ValueErrors
        print(str(e).splitlines()[0], file=sys.stderr)
        return 2
    except OSError as e:
        print(f"models: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
