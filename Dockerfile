# One image for every service of docker-compose.yml: the lfd-panda package and its console
# commands (sim, serve, collect, learn). CPU-only torch (the default PyPI wheel pulls CUDA).
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 OMP_NUM_THREADS=1 MPLBACKEND=Agg
WORKDIR /app

# gcc for the one compiled piece (learn/discrete_point.c, the policy's per-state query); slim has the headers
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev && rm -rf /var/lib/apt/lists/*
RUN pip install --no-cache-dir "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml setup.py ./
COPY sim ./sim
COPY collect ./collect
COPY learn ./learn
COPY serve ./serve
RUN pip install --no-cache-dir .

# models and recordings are mounted here (see docker-compose.yml)
VOLUME ["/data"]
CMD ["sim", "run", "--help"]
