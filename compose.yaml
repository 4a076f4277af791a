# The whole system, wired in one place.
#
#   docker compose up                      # every service in its own container
#   python -m common.launch compose.yaml   # the same stack as local processes
#
# Every project service is built from the one Dockerfile and configured only
# through `environment:` (the same variables its --help lists). Services reach
# the router at tcp/router:7447; common.launch rewrites that endpoint to
# 127.0.0.1 (and its --port) when it runs the stack without Docker.
#
# Each service logs in to the router as itself (ZENOH_USER/ZENOH_PASSWORD);
# the router's access control (zenoh/router.json5) lets it put only on its own
# keys. The passwords are DEMO credentials, the same as zenoh/users.txt: a
# deployment replaces both (e.g. with an env_file kept out of the repository),
# see docs/security.md.

x-service: &service
  build: .
  depends_on: [router]
  # A crashed service comes back; the sessions retry until the router answers.
  restart: unless-stopped
  # PID 1 that reaps and forwards SIGTERM, so `docker compose down` is prompt.
  init: true

x-session-env: &session-env
  ZENOH_CONNECT: tcp/router:7447
  ZENOH_MODE: client
  AAV_NAMESPACE: aav/0
  LOG_LEVEL: INFO

# Health = the service's liveliness token {ns}/alive/<service> is on the network.
x-health: &health
  interval: 10s
  timeout: 8s
  retries: 3
  start_period: 60s   # the experts load torch and their weights first

services:
  router:
    image: eclipse/zenoh:1.10.2   # matches eclipse-zenoh==1.10.2 in pyproject.toml
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
      - ./zenoh/users.txt:/etc/zenoh/users.txt:ro   # the login dictionary router.json5 names
    ports:
      - "7447:7447"
    restart: unless-stopped
    init: true

  sim:
    <<: *service
    command: ["python", "-m", "services.sim"]
    environment:
      <<: *session-env
      ZENOH_USER: sim
      ZENOH_PASSWORD: demo-sim-change-me
      SIM_PHYSICS_HZ: "300"     # JSBSim + rate-loop rate, Hz (>= 250)
      SIM_CMD_TIMEOUT_S: "5"    # lock-step: wait this long for command k, s
      SIM_ENCODING: rgb8        # rgb8 (raw) | jpeg (for links between machines)
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "sim", "--timeout", "5"]

  far_expert:
    <<: *service
    command: ["python", "-m", "services.far_expert"]
    environment:
      <<: *session-env
      ZENOH_USER: far_expert
      ZENOH_PASSWORD: demo-far_expert-change-me
      EXPERT_WEIGHTS: weights/far.pt   # baked into the image
      EXPERT_BACKEND: openvino         # or onnxruntime, torch; both exported backends run weights/far.onnx without
                                       # torch (at f32 torch's boxes within 1e-4 px; bench.detector: the fastest)
      EXPERT_PRECISION: bf16           # or f32; bf16: openvino only, bfloat16 on a CPU with AVX512_BF16 or AMX (f32
                                       # elsewhere, logged); within the test-set bound (weights/MODEL_CARD.md)
      EXPERT_CONF: "0.5"               # confidence threshold, 0..1 (chosen on validation scenes: weights/MODEL_CARD.md)
      EXPERT_NMS_IOU: "0.5"            # NMS IoU threshold, 0..1
      EXPERT_THREADS: "1"              # torch intra-op threads (two experts share 2 cores)
      EXPERT_DEVICE: cpu               # or cuda: the network on a GPU (needs a CUDA torch or onnxruntime-gpu)
      EXPERT_NICE: "10"                # yield the CPU to the light services (router, sim, fusion, controller)
      EXPERT_POLICY: "other"           # Linux scheduling policy: other, batch or idle (SCHED_IDLE)
      EXPERT_CPUS: ""                  # CPU numbers to run on, e.g. "1"; empty = any (bench.latency --pin-experts)
      EXPERT_WINDOW_INPUT: "0"         # px; 416: read only fusion's window of the frame when it names one
                                       # (FUSION_SCHEDULE_WINDOW); 0 = always the whole frame
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "far_expert", "--timeout", "5"]

  near_expert:
    <<: *service
    command: ["python", "-m", "services.near_expert"]
    environment:
      <<: *session-env
      ZENOH_USER: near_expert
      ZENOH_PASSWORD: demo-near_expert-change-me
      EXPERT_WEIGHTS: weights/near.pt
      EXPERT_BACKEND: openvino         # or onnxruntime, torch (weights/near.pt itself)
      EXPERT_PRECISION: bf16
      EXPERT_CONF: "0.5"
      EXPERT_NMS_IOU: "0.5"
      EXPERT_THREADS: "1"
      EXPERT_DEVICE: cpu
      EXPERT_NICE: "10"
      EXPERT_POLICY: "other"
      EXPERT_CPUS: ""
      EXPERT_WINDOW_INPUT: "0"
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "near_expert", "--timeout", "5"]

  fusion:
    <<: *service
    command: ["python", "-m", "services.fusion"]
    environment:
      <<: *session-env
      ZENOH_USER: fusion
      ZENOH_PASSWORD: demo-fusion-change-me
      FUSION_MODE: dual         # dual | near | far (the paper's baselines)
      FUSION_GATE: paper        # paper (argmin D_k, L1 to the image centre) | confidence | tracked
      FUSION_SMOOTHING: ma5     # ma5 (moving average over FUSION_WINDOW) | kalman | none
      FUSION_WINDOW: "5"        # N frames of smoothing (paper: 5)
      FUSION_DEADLINE_S: "1.0"  # wall time a frame waits for the slower expert, s (lock-step; ~0.08 in real time)
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "fusion", "--timeout", "5"]

  controller:
    <<: *service
    command: ["python", "-m", "services.controller"]
    environment:
      <<: *session-env
      ZENOH_USER: controller
      ZENOH_PASSWORD: demo-controller-change-me
      # Gains and limits keep the defaults documented in services/controller/core.py
      # (ControllerConfig); override any with CONTROLLER_<FIELD>, e.g.
      # CONTROLLER_FINAL_DESCENT_MPS: "0.9"  (see python -m services.controller --help)
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "controller", "--timeout", "5"]
