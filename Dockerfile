FROM python:3.11-slim
WORKDIR /srv/e4p
COPY pyproject.toml README.md ./
COPY e4p e4p
COPY app app
COPY worker worker
COPY migrations migrations
# torch first, pinned: pick the CPU or CUDA build of 2.13.0 that fits the host
ARG TORCH_SPEC=torch==2.13.0
RUN pip install --no-cache-dir "$TORCH_SPEC" && pip install --no-cache-dir .
ENV E4P_DATA_DIR=/data
VOLUME /data
EXPOSE 8000
CMD ["e4p", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
