# The geoloc image for the Kubernetes build jobs (deploy/k8s/*.yaml): Debian 12, set up by the project's
# own scripts/setup.sh, release build, then only the runtime libraries in the final image.
# Build from the repository root:  docker build -f deploy/k8s/Dockerfile -t geoloc:latest .
# (Not yet built here: this machine has no container engine.)
FROM debian:bookworm AS build
RUN apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      ca-certificates curl build-essential python3 python3-venv python3-pip \
    && rm -rf /var/lib/apt/lists/*
RUN curl -sSf https://sh.rustup.rs | sh -s -- -y --profile minimal
ENV PATH=/root/.cargo/bin:$PATH
WORKDIR /src
COPY . .
RUN ./scripts/setup.sh && cargo build --release -p geoloc \
    && cp "$(find .venv/lib -path '*onnxruntime/capi/libonnxruntime.so*' -type f | head -n 1)" /libonnxruntime.so

FROM debian:bookworm-slim
RUN apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      libopencv-calib3d406 libopencv-features2d406 libopencv-imgcodecs406 libopencv-imgproc406 \
      libopencv-videoio406 libgdal32 ca-certificates \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/target/release/geoloc /usr/local/bin/geoloc
COPY --from=build /libonnxruntime.so /usr/local/lib/libonnxruntime.so
ENV ORT_DYLIB_PATH=/usr/local/lib/libonnxruntime.so
RUN geoloc --version
ENTRYPOINT []
