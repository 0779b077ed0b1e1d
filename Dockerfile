# One image for every service: `hgcr <service>` is the entry point.
# Pinned base: the Python patch release and the Debian release (bump deliberately).
FROM python:3.11.11-slim-bookworm

ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 \
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
WORKDIR /app

# A C compiler: the learner's network kernel (common/algo/stack_kernel.c) is compiled for the CPU it
# runs on at first use (about a second); without one the learner falls back to slower PyTorch ops.
RUN apt-get update \
 && apt-get install -y --no-install-recommends gcc libc6-dev \
 && rm -rf /var/lib/apt/lists/*

# Dependencies in their own layers, before the code: an edit to the code reuses them.
# The CPU build of torch first, so the project's `torch>=2.3` does not pull a CUDA build.
ARG TORCH="torch==2.13.0"
ARG TORCH_INDEX="https://download.pytorch.org/whl/cpu"
RUN pip install --index-url "${TORCH_INDEX}" "${TORCH}"
COPY pyproject.toml README.md ./
RUN python -c "import tomllib; print('\n'.join(d for d in tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies'] if not d.startswith('torch')))" > /tmp/requirements.txt \
 && pip install -r /tmp/requirements.txt

COPY common ./common
COPY services ./services
COPY compose.yaml ./
RUN pip install --no-deps . \
 && useradd --create-home --uid 1000 hgcr \
 && mkdir -p /data/logs /data/checkpoints \
 && chown -R hgcr:hgcr /data
USER hgcr

ENTRYPOINT ["hgcr"]
CMD ["--help"]
