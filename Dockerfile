# One image for every service of docker-compose.yml: the lfd-panda package and its console
# commands (sim, serve, collect, learn). CPU-only torch (the default PyPI wheel pulls CUDA).
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1 MPLBACKEND=Agg
WORKDIR /app

RUN pip install --no-cache-dir "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml ./
COPY sim ./sim
COPY collect ./collect
COPY learn ./learn
COPY serve ./serve
RUN pip install --no-cache-dir .

# models and recordings are mounted here (see docker-compose.yml)
VOLUME ["/data"]
CMD ["sim", "run", "--help"]
