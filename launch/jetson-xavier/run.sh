#!/usr/bin/env bash
#! Starts the geoloc pipeline on a Jetson AGX Xavier (used by geoloc.service).
set -euo pipefail
# JetPack's ONNX Runtime with the CUDA and TensorRT providers (adjust to where it is installed).
export ORT_DYLIB_PATH="${ORT_DYLIB_PATH:-/usr/lib/aarch64-linux-gnu/libonnxruntime.so}"
# Maximum clocks for steady latency (needs root; harmless if it fails).
jetson_clocks >/dev/null 2>&1 || true
exec /opt/geoloc/bin/geoloc launch --config "${GEOLOC_PIPELINE:-/opt/geoloc/pipeline.toml}"
