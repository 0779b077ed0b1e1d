# One image for every service: `hgcr <service>` is the entry point.
FROM python:3.11-slim

ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1
WORKDIR /app

# The CPU build of torch first, so the project's `torch>=2.3` does not pull a CUDA build.
ARG TORCH="torch==2.13.0"
ARG TORCH_INDEX="https://download.pytorch.org/whl/cpu"
RUN pip install --index-url "${TORCH_INDEX}" "${TORCH}"

COPY pyproject.toml README.md ./
COPY common ./common
COPY services ./services
RUN pip install .

ENTRYPOINT ["hgcr"]
CMD ["--help"]
