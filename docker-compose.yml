# The closed loop as containers: a zenoh router, the simulated robot, the policy and a recorder.
# Every node is a zenoh *client* of the router (no multicast scouting; only the router listens, and
# only on the compose network). Put a model at ./data/model.lfd (learn fit ...) first:
#
#   docker compose up            # recording lands in ./data/live.mcap
#
# The router image is Eclipse's own zenohd; `serve router` is the same role in Python.
services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "127.0.0.1:7447:7447"      # reachable from this host only

  sim:
    build: .
    image: lfd-panda:latest
    depends_on: [router]
    command: ["sim", "run", "--task", "reach", "--pushes", "human",
              "--mode", "client", "--connect", "tcp/router:7447"]

  policy:
    image: lfd-panda:latest
    depends_on: [router, sim]
    volumes: ["./data:/data"]
    command: ["serve", "start", "--model", "/data/model.lfd",
              "--mode", "client", "--connect", "tcp/router:7447"]

  recorder:            # refuses to replace an existing data/live.mcap: move it away, or add "--overwrite"
    image: lfd-panda:latest
    depends_on: [router, sim]
    volumes: ["./data:/data"]
    command: ["collect", "record", "--from-zenoh", "panda/**", "-o", "/data/live.mcap", "--duration", "60",
              "--mode", "client", "--connect", "tcp/router:7447"]
