# The DGP stack in containers: `docker compose up`, on the secured bus.
#
# certs:  `dgp certs` once: a local CA (its key in the dgp-ca volume, seen by this container
#         only) and one certificate per role in the dgp-certs volume, which every other
#         container mounts read-only; plus router.json5, the router's whole configuration.
# router: the official Eclipse Zenoh router image (same 1.10.2 release as the eclipse-zenoh
#         Python package) with that configuration: mTLS on tls/0.0.0.0:7447 (a process without
#         a certificate of this CA cannot open a session), the deny-by-default access-control
#         list of services/runtime/security.py (only the mpc may publish controls, only a
#         harness observations, only a service may answer its RPC or declare its liveliness
#         token), no multicast scouting, no REST plugin. Published on the host at
#         127.0.0.1:7447 only; to connect from the host, copy the certificates out:
#         `docker compose cp certs:/certs ./certs` and use `--router tls/localhost:7447
#         --tls-dir ./certs`.
# mpc, goal-flow, perception: `dgp serve <name>`, zenoh clients of the router with their role's
#         certificate; healthy once their liveliness token dgp/v1/alive/<name>/<instance> is
#         visible on the bus (the token vanishes within a second of a stopped process, and a
#         worker stuck on one input withdraws it: docs/reliability.md).
# gateway: `dgp serve gateway`, the HTTP face (POST /v1/predict-goals, /v2/health/*, /metrics);
#         binds 0.0.0.0 inside its container, published on the host at 127.0.0.1:8080 only.
#         The API key is required (/v1/* and /metrics): set DGP_GATEWAY_API_KEY in the host
#         environment, or read the key the gateway made with
#         `docker compose exec gateway cat /home/dgp/.config/dgp/gateway-api-key`
#         (a new one each time the container is recreated).
# eval:   `dgp eval --agent dgp` against the services above (what `make eval` runs); results in
#         ./results/ on the host. `docker compose up eval`.

x-dgp-image: &dgp-image
  image: dgp-stack:0.1.0
  build:
    context: .
    dockerfile: Dockerfile

services:
  certs:
    <<: *dgp-image
    command:
      - dgp
      - certs
      - --out
      - /certs
      - --ca-dir
      - /ca
      - --group-readable
      - --host
      - router
      - --host
      - localhost
      - --host
      - 127.0.0.1
    restart: "no"
    volumes:
      - dgp-certs:/certs
      - dgp-ca:/ca

  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/certs/router.json5"]
    restart: unless-stopped
    depends_on:
      certs:
        condition: service_completed_successfully
    ports:
      - "127.0.0.1:7447:7447"
    environment:
      RUST_LOG: info
    volumes:
      - dgp-certs:/certs:ro

  mpc:
    <<: *dgp-image
    command: ["dgp", "serve", "mpc"]
    restart: unless-stopped
    depends_on:
      router:
        condition: service_started
    environment:
      DGP_MPC_ZENOH_CONNECT: tls/router:7447
      DGP_MPC_TLS_DIR: /certs  # this role's certificate (dgp certs)
      DGP_MPC_INSTANCE_ID: mpc-1
      DGP_MPC_METRICS_PORT: "9102"
      DGP_MPC_METRICS_HOST: 0.0.0.0
      DGP_MPC_LOG_LEVEL: INFO
    volumes:
      - dgp-certs:/certs:ro
    healthcheck:
      test:
        - CMD-SHELL
        - python -m services.runtime.liveliness mpc --connect "$$DGP_MPC_ZENOH_CONNECT" --tls-dir /certs --instance "$$DGP_MPC_INSTANCE_ID"
      interval: 10s
      timeout: 8s
      retries: 5
      start_period: 120s

  goal-flow:
    <<: *dgp-image
    command: ["dgp", "serve", "goal-flow"]
    restart: unless-stopped
    depends_on:
      router:
        condition: service_started
    environment:
      DGP_GOAL_FLOW_ZENOH_CONNECT: tls/router:7447
      DGP_GOAL_FLOW_TLS_DIR: /certs  # this role's certificate (dgp certs)
      DGP_GOAL_FLOW_INSTANCE_ID: goal-flow-1
      DGP_GOAL_FLOW_METRICS_PORT: "9103"
      DGP_GOAL_FLOW_METRICS_HOST: 0.0.0.0
      DGP_GOAL_FLOW_LOG_LEVEL: INFO
      DGP_GOAL_FLOW_NUM_GOALS: "64"
      DGP_GOAL_FLOW_TORCH_THREADS: "1"
      # DGP_GOAL_FLOW_CHECKPOINT unset: /app/models/goal_flow.safetensors if the image has it,
      # else an UNTRAINED flow (loud warning, model_version "untrained").
    volumes:
      - dgp-certs:/certs:ro
    healthcheck:
      test:
        - CMD-SHELL
        - python -m services.runtime.liveliness goal-flow --connect "$$DGP_GOAL_FLOW_ZENOH_CONNECT" --tls-dir /certs --instance "$$DGP_GOAL_FLOW_INSTANCE_ID"
      interval: 10s
      timeout: 8s
      retries: 5
      start_period: 60s

  perception:
    <<: *dgp-image
    # The instance id is the container's hostname, so that `docker compose up --scale
    # perception=2` gives two members of the replica group "compose": they share the vehicles
    # (services/runtime/partition.py), and when one stops the other serves its vehicles.
    command: ["sh", "-c", "DGP_PERCEPTION_INSTANCE_ID=perception-$$(hostname) exec dgp serve perception"]
    restart: unless-stopped
    depends_on:
      router:
        condition: service_started
    environment:
      DGP_PERCEPTION_ZENOH_CONNECT: tls/router:7447
      DGP_PERCEPTION_TLS_DIR: /certs  # this role's certificate (dgp certs)
      DGP_PERCEPTION_REPLICA_GROUP: compose
      DGP_PERCEPTION_METRICS_PORT: "9101"
      DGP_PERCEPTION_METRICS_HOST: 0.0.0.0
      DGP_PERCEPTION_LOG_LEVEL: INFO
      # models/perception.safetensors (baked into the image) if present, else an untrained model
      DGP_PERCEPTION_CHECKPOINT: ""
      # bf16 where the CPU has amx_bf16, else int8 (AVX2/VNNI, ONNX Runtime; also on AVX512-BF16 without AMX, measured faster), else fp32
      DGP_PERCEPTION_PRECISION: auto
      DGP_PERCEPTION_COMPILE: "1"
      DGP_PERCEPTION_TORCH_THREADS: "1"
      DGP_CACHE_DIR: /cache  # the int8 models built at the first start are kept here
    volumes:
      - dgp-cache:/cache
      - dgp-certs:/certs:ro
    healthcheck:
      test:
        - CMD-SHELL
        - python -m services.runtime.liveliness perception --connect "$$DGP_PERCEPTION_ZENOH_CONNECT" --tls-dir /certs --instance "perception-$$(hostname)"
      interval: 10s
      timeout: 8s
      retries: 5
      start_period: 240s  # torch.compile (or the int8 build) of the model on first start

  gateway:
    <<: *dgp-image
    command: ["dgp", "serve", "gateway"]
    restart: unless-stopped
    depends_on:
      router:
        condition: service_started
    ports:
      - "127.0.0.1:8080:8080"
    environment:
      DGP_GATEWAY_ZENOH_CONNECT: tls/router:7447
      DGP_GATEWAY_TLS_DIR: /certs  # this role's certificate (dgp certs)
      DGP_GATEWAY_INSTANCE_ID: gateway-1
      DGP_GATEWAY_HOST: 0.0.0.0  # inside the container only; the host side is 127.0.0.1
      DGP_GATEWAY_PORT: "8080"
      DGP_GATEWAY_LOG_LEVEL: INFO
      DGP_GATEWAY_API_KEY: ${DGP_GATEWAY_API_KEY:-}  # empty: the gateway makes one (see above)
      # Host names clients may use (port ignored); others get 400 bad_host (DNS rebinding)
      DGP_GATEWAY_ALLOWED_HOSTS: ${DGP_GATEWAY_ALLOWED_HOSTS:-127.0.0.1,localhost,[::1]}
    volumes:
      - dgp-certs:/certs:ro
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/v2/health/live', timeout=3)
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 20s

  eval:
    <<: *dgp-image
    command:
      - dgp
      - eval
      - --suite
      - carnovel-lite
      - --agent
      - dgp
      - --seeds
      - "1"
      - --router
      - tls/router:7447
      - --tls-dir
      - /certs
      - --out
      - /results/dgp
      - --quiet
    restart: "no"
    user: "${DGP_UID:-10001}"
    group_add:
      - "10001"  # the certificates' group (dgp certs --group-readable)
    depends_on:
      router:
        condition: service_started
      perception:
        condition: service_healthy
      goal-flow:
        condition: service_healthy
      mpc:
        condition: service_healthy
    volumes:
      - ./results:/results
      - dgp-certs:/certs:ro

volumes:
  dgp-cache:
  dgp-certs:  # role certificates and router.json5 (dgp certs), read-only in every container
  dgp-ca:     # the CA's key: the certs container only
