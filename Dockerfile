# The image docker-compose.yml runs (FEUDALNAV_IMAGE=feudalnav:latest): the project installed in Python 3.11.
#   docker build -t feudalnav:latest . && docker compose up --scale sim-worker=4 --scale agent-worker=2
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY services services
COPY sim_worker sim_worker
COPY agent_worker agent_worker
COPY api api
COPY migrations migrations
# TORCH_INDEX: a package index that serves the CPU build of torch==2.13.0 (the default index may give a
# much larger CUDA build); empty = the default index.
ARG TORCH_INDEX=""
RUN pip install --no-cache-dir torch==2.13.0 ${TORCH_INDEX:+--index-url "$TORCH_INDEX"} \
 && pip install --no-cache-dir .
ENV FEUDALNAV_DATA_DIR=/data
VOLUME ["/data"]
ENTRYPOINT []
CMD ["feudalnav", "--help"]
