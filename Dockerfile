# The LaserNet service: `lasernet serve` (REST on 8000, gRPC on 50051) over the shipped model.
# Serving extras only (onnxruntime, fastapi, uvicorn, grpcio, ...): no torch in the image.
#
# Build anywhere with an engine and the index:
#   docker build -t lasernet .
#   docker run --rm -p 8000:8000 -p 50051:50051 --cpus 2 lasernet
# Offline: put wheels for linux x86_64 / CPython 3.11 in ./wheelhouse (the serving dependencies and
# setuptools to build the project) and the same build installs from them with --no-index.
#
# On the development machines (no Docker engine, no registry; as root, see ../shared/notes/containers.md)
# one script makes the local Debian base image once (cached), the wheelhouse, and the image:
#   python3 scripts/container/build.py --tag dev          # -> localhost/lasernet:dev, prints its size
#   python3 scripts/container/run.py --tag dev -- lasernet serve --host 127.0.0.1
# which comes down to:
#   buildah --storage-driver vfs bud --isolation chroot --format docker \
#     --build-arg BASE_IMAGE=localhost/debian-python:bookworm -t localhost/lasernet:dev .
#
# Settings come from the command line or LASERNET_* variables (LASERNET_HTTP_PORT, LASERNET_GRPC_PORT,
# LASERNET_MODEL, ...); onnxruntime's threads follow the container's CPU limit.

ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS builder
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PYTHONDONTWRITEBYTECODE=1
WORKDIR /src
# .dockerignore lets in only what the package needs (and wheelhouse/ when there is one).
COPY . /src
RUN python3 -m venv /opt/venv \
 && if ls /src/wheelhouse/*.whl >/dev/null 2>&1; then \
        /opt/venv/bin/pip install --no-index --find-links /src/wheelhouse "/src[serve]"; \
    else \
        /opt/venv/bin/pip install "/src[serve]"; \
    fi \
 && if /opt/venv/bin/python -c "import torch" 2>/dev/null; then echo "torch must not be in the image" >&2; exit 1; fi

FROM ${BASE_IMAGE}
# onnxruntime (1.32) would otherwise start its telemetry client: a service should not send usage
# data, and the client warns at every start that it cannot write its id (the user has no home).
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    ORT_DISABLE_TELEMETRY=1
# A fixed uid, so volume permissions and Kubernetes' runAsNonRoot checks can name it.
RUN groupadd --gid 10001 lasernet \
 && useradd --uid 10001 --gid 10001 --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin lasernet
COPY --from=builder /opt/venv /opt/venv
# The shipped models at a path that does not name the Python version: LASERNET_MODEL=/models/lasernet-int8-w7.onnx
# on x86 nodes without VNNI (models/README.md, "int8 depends on the CPU"). find_spec locates without importing.
RUN ln -s "$(python -c "import importlib.util, pathlib; print(pathlib.Path(importlib.util.find_spec('service').origin).parent / 'models')")" /models \
 && test -f /models/lasernet.onnx && test -f /models/lasernet-fp32.onnx && test -f /models/lasernet-int8-w7.onnx
USER 10001:10001
WORKDIR /tmp
EXPOSE 8000 50051
# Every interface, as a setting rather than a flag, so that LASERNET_HOST can still change it (flags win).
ENV LASERNET_HOST=0.0.0.0
# `lasernet health` reads the same LASERNET_* settings as serve (port, TLS, interface): 0 ready, 1 not
# (503 while the model warms up or drains, or nothing listening). It cannot see serve's flags: set the port,
# host and TLS as LASERNET_* variables (-e LASERNET_HTTP_PORT=9000), not as flags to serve.
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 CMD ["lasernet", "health", "--timeout", "4"]
ENTRYPOINT ["lasernet"]
CMD ["serve"]
