# One image for every gspl service (replay, learner, actor, planner); see compose.yaml.
# Build from the repository root: docker build -f deploy/Dockerfile .
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src
# The CPU build of torch from the PyTorch index first, so the project's pin is satisfied
# without pulling the CUDA wheels from PyPI.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

COPY pyproject.toml README.md ./
COPY common ./common
COPY services ./services
RUN pip install . && rm -rf /src

RUN useradd --create-home --uid 1000 gspl && mkdir -p /data/runs && chown -R gspl /data
USER gspl
WORKDIR /data
EXPOSE 9100
ENTRYPOINT ["gspl"]
CMD ["--help"]
