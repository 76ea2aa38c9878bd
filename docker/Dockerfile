# RoPotter console image (CPU). Build from the repository root:
#   docker build -f docker/Dockerfile -t ropotter .
# torch comes from the official CPU wheel index (a build arg, so a CUDA index can be swapped in).
FROM python:3.11-slim-bookworm

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    OMP_NUM_THREADS=2 \
    SDL_VIDEODRIVER=dummy

# libusb: Open3D and RealSense; libgl/libglib/libgomp: Open3D and MuJoCo (franky-sim) at import
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgl1 libglib2.0-0 libgomp1 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/ropotter
COPY pyproject.toml README.md ./
COPY ropotter_core ropotter_core
COPY app app
COPY benchmarks benchmarks
COPY static static

# the CPU torch wheel first, so `pip install -e .` finds its pin already satisfied
RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}" \
 && pip install -e ".[hw]"

EXPOSE 8000 8080
VOLUME ["/data"]
# Bound beyond localhost the API needs a token: give --token (or ROPOTTER_TOKEN via compose),
# otherwise one is generated and printed at start.
CMD ["ropotter", "console", "--host", "0.0.0.0", "--sessions", "/data/sessions", "--checkpoints", "/data/checkpoints"]
