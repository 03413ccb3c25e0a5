# Local policy server on the CPU plus mock robots, for trying the stack and load testing without a GPU.
# Bearer tokens are on, as in production: every service reads one token from ABP_TOKEN (a Compose secret).
#   export ABP_TOKEN=$(openssl rand -hex 32)
#   docker compose -f deploy/compose.yaml up --build                       # server + 16 mock robots, 60 s
#   ROBOTS=64 DURATION_S=120 docker compose -f deploy/compose.yaml up --build loadtest
#   docker compose -f deploy/compose.yaml --profile sim up --build --scale robot=4  # full clients, sim arm
#   docker compose -f deploy/compose.yaml --profile replicas up --build     # two replicas; then
#     docker compose -f deploy/compose.yaml stop server                      # and watch the robots fail over
# The load test writes its JSON report into the `reports` volume:
#   docker compose -f deploy/compose.yaml cp loadtest:/var/lib/abp/loadtest.json .
# Plaintext on a private bridge network only; see deploy/README.md for TLS. The mock robots share the one
# token, so they are one client to the server's per-client limits, which are sized here for up to 256 of them
# at 30 Hz (MAX_STREAMS_PER_CLIENT, MAX_REQUESTS_PER_S_PER_CLIENT); in production each robot has its own token
# and the Helm chart's limits (4 calls, 120 requests/s per client) apply.
name: abpolicy

secrets:
  robot_token:
    environment: ABP_TOKEN

x-server: &server
  build:
    context: ..
    dockerfile: deploy/docker/server.Dockerfile
    target: cpu
  image: abp-server:cpu
  command:
    - --model=/models/oracle
    - --device=cpu
    - --listen=0.0.0.0:50051
    - --metrics=0.0.0.0:9464
    - --max-batch=16
    - --max-wait-ms=2
    - --plaintext
    - --auth-tokens=/run/secrets/robot_token
    - --max-streams-per-client=${MAX_STREAMS_PER_CLIENT:-256}
    - --max-requests-per-second-per-client=${MAX_REQUESTS_PER_S_PER_CLIENT:-8000}
  secrets:
    - robot_token
  environment:
    RUST_LOG: info,ort=warn
  healthcheck:
    test: ["CMD", "grpc_health_probe", "-addr=127.0.0.1:50051", "-service=abpolicy.v1.PolicyService"]
    interval: 5s
    timeout: 3s
    start_period: 30s
    retries: 5
  user: "10001:10001"
  read_only: true
  tmpfs:
    - /tmp
  cap_drop:
    - ALL
  security_opt:
    - no-new-privileges:true
  stop_grace_period: 40s
  restart: unless-stopped

x-client: &client
  build:
    context: ..
    dockerfile: deploy/docker/client.Dockerfile
  image: abp-client:latest
  secrets:
    - robot_token
  environment:
    RUST_LOG: info
  user: "10001:10001"
  read_only: true
  cap_drop:
    - ALL
  security_opt:
    - no-new-privileges:true

services:
  server:
    <<: *server
    ports:
      - "50051:50051"
      - "9464:9464"

  # A second replica for failover tests (profile `replicas`; set ABP_SERVERS to both URLs).
  server-2:
    <<: *server
    profiles: ["replicas"]
    ports:
      - "50052:50051"
      - "9465:9464"

  # N mock robots in one process (abp-loadtest), each a full policy link streaming at the control rate.
  loadtest:
    <<: *client
    build:
      context: ..
      dockerfile: deploy/docker/loadtest.Dockerfile
    image: abp-loadtest:latest
    depends_on:
      server:
        condition: service_healthy
      server-2:
        condition: service_healthy
        required: false
    command:
      - --server=${ABP_SERVERS:-http://server:50051}
      - --robots=${ROBOTS:-16}
      - --duration=${DURATION_S:-60}
      - --rate=30
      - --token-file=/run/secrets/robot_token
      - --report=/var/lib/abp/loadtest.json
    volumes:
      - reports:/var/lib/abp

  # The real edge client with the simulated arm (profile `sim`; scale with --scale robot=N).
  robot:
    <<: *client
    profiles: ["sim"]
    depends_on:
      server:
        condition: service_healthy
    command:
      - run
      - --server=${ABP_SERVERS:-http://server:50051}
      - --robot=sim
      - --token-file=/run/secrets/robot_token
      # The oracle model's `goal` extra: target joint angles (rad) and gripper opening (m).
      - --goal=${GOAL:-0.2,0.4,-0.4,0.1,0.3,-0.2,0.03}
    restart: on-failure

volumes:
  reports: {}
