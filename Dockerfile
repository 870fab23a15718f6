# The cell's image for the Jetson Orin Nano: JetPack 6 (L4T r36), Python 3.10 and NVIDIA's CUDA torch from
# the base image. Run line (camera, CAN on the host network, the GPU):
#   docker run --runtime nvidia --network host --device /dev/video0 -v /var/lib/cuttage:/data IMAGE
ARG BASE=dustynv/l4t-pytorch:r36.2.0
FROM ${BASE}

WORKDIR /opt/cuttage
COPY requirements.txt .
# torch comes with the base (its CUDA build satisfies requirements.txt's range); onnxruntime on the Jetson
# is NVIDIA's onnxruntime-gpu wheel for JetPack 6, with the TensorRT and CUDA providers.
RUN pip3 install --no-cache-dir -r requirements.txt
COPY . .
# The C kernels of the IK and the planner, compiled for this CPU.
RUN python3 -m app.kinematics.build
ENTRYPOINT ["python3", "-m", "app"]
CMD ["run"]
