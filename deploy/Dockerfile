# Build: docker build -f deploy/Dockerfile -t colabsfm .
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
# protoc comes from the protoc-bin-vendored crate (no system package needed). The network's
# weights (model/weights/) are compiled into the binary; ONNX Runtime's library comes from the
# onnxruntime PyPI wheel (scripts/fetch-onnxruntime.sh) and is loaded at run time.
RUN apt-get update && apt-get install -y --no-install-recommends python3-pip \
 && rm -rf /var/lib/apt/lists/* \
 && scripts/fetch-onnxruntime.sh \
 && cargo build --release -p colabsfm --locked

FROM debian:bookworm-slim
RUN groupadd --system --gid 10001 colabsfm \
 && useradd --system --uid 10001 --gid 10001 --home /var/lib/colabsfm colabsfm \
 && mkdir -p /var/lib/colabsfm && chown colabsfm /var/lib/colabsfm
COPY --from=build /src/target/release/colabsfm /usr/local/bin/colabsfm
COPY --from=build /src/target/onnxruntime/libonnxruntime.so.1.31.1 /usr/local/lib/libonnxruntime.so.1.31.1
COPY deploy/colabsfm.toml /etc/colabsfm/colabsfm.toml
USER colabsfm
ENV COLABSFM_CONFIG=/etc/colabsfm/colabsfm.toml \
    ORT_DYLIB_PATH=/usr/local/lib/libonnxruntime.so.1.31.1 \
    COLABSFM_LISTEN=0.0.0.0:50051 \
    COLABSFM_DATA_DIR=/var/lib/colabsfm
EXPOSE 50051
VOLUME /var/lib/colabsfm
STOPSIGNAL SIGTERM
ENTRYPOINT ["colabsfm"]
CMD ["serve"]
