# fleetrl serve, with the ONNX Runtime library. Build from the repository root:
#   docker build -f deploy/Dockerfile -t fleetrl .
# Run (the token from a secret, never baked in):
#   docker run -p 8080:8080 -e FLEETRL_TOKEN=... -e FLEETRL_DISPATCHER=http://... fleetrl

FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin fleetrl

# ONNX Runtime's shared library from the PyPI wheel pinned in training/requirements.txt (the
# same one scripts/setup-ort installs); it needs only libc and libstdc++.
FROM python:3.11-slim-bookworm AS onnxruntime
COPY training/requirements.txt /tmp/requirements.txt
RUN set -eu; \
    v="$(sed -n 's/^onnxruntime==\([0-9.]*\).*/\1/p' /tmp/requirements.txt)"; \
    pip download --quiet --no-deps --only-binary=:all: "onnxruntime==$v" -d /tmp/w; \
    mkdir -p /opt/onnxruntime; \
    python -c "import sys, zipfile; z = zipfile.ZipFile(sys.argv[1]); open('/opt/onnxruntime/libonnxruntime.so', 'wb').write(z.read('onnxruntime/capi/libonnxruntime.so.' + sys.argv[2]))" /tmp/w/onnxruntime-*.whl "$v"

FROM debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates libstdc++6 \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/target/release/fleetrl /usr/local/bin/fleetrl
COPY --from=onnxruntime /opt/onnxruntime/libonnxruntime.so /opt/onnxruntime/libonnxruntime.so
COPY models/ /opt/fleetrl/models/
COPY data/ /opt/fleetrl/data/
COPY deploy/fleetrl.toml /etc/fleetrl/fleetrl.toml
ENV ORT_DYLIB_PATH=/opt/onnxruntime/libonnxruntime.so \
    FLEETRL_DATA=/opt/fleetrl/data \
    FLEETRL_MODEL=/opt/fleetrl/models/policy.onnx \
    FLEETRL_LISTEN=0.0.0.0:8080 \
    FLEETRL_AUDIT_LOG=/var/lib/fleetrl/audit.jsonl
RUN mkdir -p /var/lib/fleetrl && chown 65532:65532 /var/lib/fleetrl
USER 65532:65532
EXPOSE 8080
# bash (Essential in Debian, unlike curl) speaks just enough HTTP: healthy while /readyz is 200.
HEALTHCHECK --interval=10s --timeout=2s CMD ["bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/8080 && printf 'GET /readyz HTTP/1.0\\r\\n\\r\\n' >&3 && head -n 1 <&3 | grep -q ' 200 '"]
ENTRYPOINT ["fleetrl", "serve", "--config", "/etc/fleetrl/fleetrl.toml", "--log-json"]
