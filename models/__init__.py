"""The detector network (YOLOv5s, compatible with ultralytics/yolov5 checkpoints) and its runtime.

yolo.py is the network, yolov5s.py its config, processing.py the one pre- and postprocessing of every backend,
runtime.py the torch and onnxruntime backends and the ONNX export, weights.py our safe weights file and
yolov5_import.py the import of yolov5's pickled checkpoints. `python -m models` imports and exports; see
models/README.md.
"""
