# AdaWAM Serve on a CUDA GPU.
#
#   docker build -f deploy/docker/Dockerfile -t adawam-serve .
#   docker run --gpus all -p 8080:8080 -p 50051:50051 -p 8000:8000 \
#     -v "$PWD/my-model:/models:ro" -e ADAWAM_MODEL_DIR=/models adawam-serve
#
# libtorch comes from the torch wheel (the one tch 0.26 is built against);
# the wheel's CUDA libraries come along, so the runtime image needs only the
# host's driver (NVIDIA Container Toolkit). Without ADAWAM_MODEL_DIR the
# server serves the embedded default model. Node.js and npm build the
# inspector page (/ui) into the binary; the runtime image needs neither.

ARG RUST_VERSION=1.95
ARG CUDA_IMAGE=nvidia/cuda:12.8.1-runtime-ubuntu24.04

FROM rust:${RUST_VERSION}-bookworm AS build
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3-venv python3-pip nodejs npm \
 && rm -rf /var/lib/apt/lists/*
RUN python3 -m venv /opt/torch \
 && /opt/torch/bin/pip install --no-cache-dir torch==2.13.0
ENV PATH=/opt/torch/bin:$PATH \
    LIBTORCH_USE_PYTORCH=1
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p adawam-server --bin adawam
# libtorch and the CUDA libraries it was built with, in one folder.
RUN mkdir -p /opt/adawam/lib \
 && site="$(/opt/torch/bin/python -c 'import site; print(site.getsitepackages()[0])')" \
 && cp -a "$site"/torch/lib/. /opt/adawam/lib/ \
 && for d in "$site"/nvidia/*/lib; do if [ -d "$d" ]; then cp -a "$d"/. /opt/adawam/lib/; fi; done \
 && cp target/release/adawam /opt/adawam/adawam

FROM ${CUDA_IMAGE}
RUN groupadd --system --gid 10001 adawam \
 && useradd --system --uid 10001 --gid adawam --no-create-home --shell /usr/sbin/nologin adawam \
 && mkdir -p /models && chown adawam:adawam /models
COPY --from=build /opt/adawam /opt/adawam
ENV LD_LIBRARY_PATH=/opt/adawam/lib \
    ADAWAM_HOST=0.0.0.0 \
    ADAWAM_DEVICE=cuda \
    ADAWAM_LOG_FORMAT=json
VOLUME ["/models"]
EXPOSE 8080 50051 8000
USER 10001:10001
ENTRYPOINT ["/opt/adawam/adawam"]
CMD ["serve"]
