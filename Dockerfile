# DGP stack image: every `dgp` command (services, supervisor, harness) runs from it.
#
#   docker build -t dgp-stack:0.1.0 .
#   docker compose up            # router (eclipse/zenoh) + services, see docker-compose.yml
#
# Versions are pinned in pyproject.toml. By default torch comes from the package index pip is
# configured with; pass `--build-arg TORCH_INDEX_URL=<a CPU-only wheel index>` to get the same
# version numbers without CUDA libraries (a much smaller image).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    OMP_WAIT_POLICY=PASSIVE

WORKDIR /app

# Heavy, rarely changing layer first.
ARG TORCH_INDEX_URL=""
RUN pip install ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} torch==2.14.1 torchvision==0.29.1

# The project, installed in place (editable) so repository-relative files such as
# models/actuation_default.json and the numba cache live under /app.
COPY pyproject.toml README.md ./
COPY protos ./protos
COPY services ./services
COPY clients ./clients
COPY training ./training
COPY bench ./bench
COPY models ./models
RUN pip install -e . \
    && useradd --create-home --uid 10001 dgp \
    && mkdir -p /cache /certs /ca \
    && chown -R dgp:dgp /app /cache /certs /ca

USER dgp

# Compile the planner once at build time (numba cache=True), so a container is ready in seconds.
RUN python -c "from services.mpc.service import build_spec; build_spec().warmup()"

CMD ["dgp", "--help"]
