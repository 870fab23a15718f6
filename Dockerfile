# The cell's image for the Jetson Orin Nano: JetPack 6 (L4T r36), Python 3.10 and NVIDIA's CUDA torch from
# the base image; the project, its requirements and the detector's weights (models/weights/). Run line
# (the GPU, the camera, CAN on the host's network, the configuration, the tray book and the control socket):
#   docker run -d --name cuttage --restart on-failure --stop-timeout 30 --runtime nvidia --network host \
#     --device /dev/video0 --device /dev/bus/usb -v /etc/cuttage:/etc/cuttage:ro \
#     -v /var/lib/cuttage:/var/lib/cuttage -v /run/cuttage:/run/cuttage IMAGE
# (/dev/video0: the LeTMC-520's colour over V4L2; /dev/bus/usb: its depth over OpenNI2, which talks libusb.)
ARG BASE=dustynv/l4t-pytorch:r36.2.0
FROM ${BASE}

ENV PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1
WORKDIR /opt/cuttage
COPY requirements.txt .
# torch comes with the base (its CUDA build satisfies requirements.txt's range); onnxruntime on the Jetson
# is NVIDIA's onnxruntime-gpu wheel for JetPack 6, with the TensorRT and CUDA providers.
RUN pip3 install --no-cache-dir -r requirements.txt
COPY . .
# The depth stream needs the camera vendor's OpenNI2 runtime (libOpenNI2.so and its Drivers folder) for
# aarch64, which is not on PyPI: build with `--build-arg OPENNI2=DIR` where DIR (inside the build context)
# holds it; it lands in /usr/lib/OpenNI2, the default camera.openni2_dir.
ARG OPENNI2=
RUN if [ -n "$OPENNI2" ]; then mkdir -p /usr/lib/OpenNI2 && cp -r "$OPENNI2"/. /usr/lib/OpenNI2/; fi
# The C kernels of the IK and the planner, compiled for this CPU; the default configuration must be valid.
RUN python3 -m app.build && python3 -m app config check app/cell.toml
# docker stop sends SIGTERM: the current cutting is finished or aborted safely, then exit 0 (--stop-timeout
# must exceed service.stop_timeout).
STOPSIGNAL SIGTERM
HEALTHCHECK --interval=30s --timeout=10s --start-period=300s CMD ["python3", "-m", "app", "ctl", "status", \
    "--socket", "/run/cuttage/ctl.sock"]
ENTRYPOINT ["python3", "-m", "app"]
# /etc/cuttage/cell.toml from the host (systemd/install.sh writes one); `IMAGE serve --sim --data-dir /tmp/d
# --socket /tmp/ctl.sock` runs the image's own configuration's simulated cell instead.
CMD ["--config", "/etc/cuttage/cell.toml", "serve"]
