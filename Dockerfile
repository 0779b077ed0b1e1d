# One image for every service: `hgcr <service>` is the entry point.
#   docker build -t hgcr:latest .                                   # the pinned official Python image, torch's CPU index
#   podman build --build-arg BASE=localhost/debian-base:bookworm --build-arg TORCH=torch==2.13.0+cpu \
#       --build-arg TORCH_PIP_ARGS="--find-links /opt/wheels" -v /opt/wheels:/opt/wheels:ro -t hgcr:latest .
#                                          # a local CPU wheel (deploy/podman/images.py builds it so, base included)
# BASE is any Debian bookworm image with python3 (3.11) and its venv module: the pinned official image
# by default (bump deliberately), or one made with debootstrap where no registry is reachable
# (docs/deploy.md, "Containers, executed"). Both stages use it, so the venv's python is the base's own.
ARG BASE=python:3.11.11-slim-bookworm

# ---- build: a compiler, the dependencies and the network kernel; none of it but the venv ships
FROM ${BASE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PATH=/opt/venv/bin:$PATH
RUN apt-get update \
 && apt-get install -y --no-install-recommends gcc libc6-dev \
 && rm -rf /var/lib/apt/lists/* \
 && python3 -m venv /opt/venv
# The CPU build of torch first, so the project's `torch>=2.3` is already satisfied and pip never pulls
# a CUDA build. TORCH_PIP_ARGS says where it comes from (an index, or a folder of wheels mounted in).
ARG TORCH="torch==2.13.0"
ARG TORCH_PIP_ARGS="--index-url https://download.pytorch.org/whl/cpu"
RUN pip install ${TORCH_PIP_ARGS} "${TORCH}"
# Dependencies in their own layer, before the code: an edit to the code reuses them.
COPY pyproject.toml README.md /src/
RUN python -c "import tomllib; print('\n'.join(d for d in tomllib.load(open('/src/pyproject.toml', 'rb'))['project']['dependencies'] if not d.startswith('torch')))" > /tmp/requirements.txt \
 && pip install -r /tmp/requirements.txt
COPY common /src/common
COPY services /src/services
# the learner's network kernel (common/algo/stack_kernel.c) for x86-64-v3, loaded where no compiler is;
# on another CPU the learner uses PyTorch's ops (same results, slower updates)
RUN pip install --no-deps /src \
 && mkdir -p /opt/hgcr/kernel \
 && if [ "$(uname -m)" = x86_64 ]; then cd /tmp && python -m common.algo.stack_kernel /opt/hgcr/kernel; fi
# what no service reads (C headers, torch's own tests, PyBullet's sample robots and gym envs: the world
# loads plane.urdf only); the image's smoke run (make test-deploy) starts every service from what is left
RUN site=/opt/venv/lib/python3.11/site-packages \
 && rm -rf "$site/torch/include" "$site/torch/test" "$site/casadi/include" "$site/pybullet_envs" \
 && find "$site/pybullet_data" -mindepth 1 -maxdepth 1 ! -name 'plane*' ! -name '__init__.py' -exec rm -rf {} +

# ---- runtime: the base, the venv, the kernel; no compiler, no tests, no pip cache
FROM ${BASE}
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1 HGCR_STACK_KERNEL_DIR=/opt/hgcr/kernel \
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
COPY --from=build /opt/venv /opt/venv
COPY --from=build /opt/hgcr /opt/hgcr
WORKDIR /app
COPY compose.yaml compose.worker.yaml ./
RUN useradd --create-home --uid 1000 hgcr \
 && mkdir -p /data/logs /data/checkpoints \
 && chown -R hgcr:hgcr /data
USER hgcr

ENTRYPOINT ["hgcr"]
CMD ["--help"]
