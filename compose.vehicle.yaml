# The landing system on a real vehicle's companion computer: no sim.
#
#   docker compose -f compose.vehicle.yaml up
#   python -m common.launch compose.vehicle.yaml      # the same, as local processes
#
# A real camera feeds the experts (services.camera -> {ns}/camera/frame), fusion
# gates their boxes, and the MAVLink bridge hands every fused target to the
# autopilot as LANDING_TARGET (PX4 precision landing / ArduPilot PLND_TYPE=1).
# The controller runs too but only steers the vehicle with MAVLINK_OFFBOARD=1;
# its safety limits read the autopilot's state through the bridge. How to
# connect PX4 SITL, ArduPilot SITL and a real camera: docs/vehicle.md.
#
# Logins as in compose.yaml (DEMO credentials, zenoh/users.txt; docs/security.md).

x-service: &service
  build: .
  depends_on: [router]
  restart: unless-stopped
  init: true

x-session-env: &session-env
  ZENOH_CONNECT: tcp/router:7447
  ZENOH_MODE: client
  AAV_NAMESPACE: aav/0
  LOG_LEVEL: INFO

x-health: &health
  interval: 10s
  timeout: 8s
  retries: 3
  start_period: 60s

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
      - ./zenoh/users.txt:/etc/zenoh/users.txt:ro
    ports:
      - "7447:7447"
    restart: unless-stopped
    init: true

  camera:
    <<: *service
    command: ["python", "-m", "services.camera"]
    devices:
      - /dev/video0:/dev/video0       # the downward camera (V4L2)
    environment:
      <<: *session-env
      ZENOH_USER: camera
      ZENOH_PASSWORD: demo-camera-change-me
      CAMERA_SOURCE: "0"              # V4L2 index, a file, a folder, an rtsp:// URL or a GStreamer pipeline
      CAMERA_RATE_HZ: "10"            # frames per second, Hz (0 = the camera's own)
      CAMERA_CROP_SQUARE: "1"         # the experts were trained on square frames
      CAMERA_SIZE: 448x448            # px, the size the experts were trained at
      CAMERA_CALIBRATION: ""          # OpenCV YAML/JSON camera matrix + distortion (empty: pinhole of CAMERA_HFOV_DEG)
      CAMERA_HFOV_DEG: "90"           # deg, without a calibration
      CAMERA_ENCODING: rgb8           # jpeg between machines
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "camera", "--timeout", "5"]

  far_expert:
    <<: *service
    command: ["python", "-m", "services.far_expert"]
    environment:
      <<: *session-env
      ZENOH_USER: far_expert
      ZENOH_PASSWORD: demo-far_expert-change-me
      EXPERT_FRAME_SOURCE: camera     # read {ns}/camera/frame, not the sim's
      EXPERT_WEIGHTS: weights/far.pt
      EXPERT_CONF: "0.5"
      EXPERT_THREADS: "1"
      EXPERT_NICE: "10"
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
      EXPERT_FRAME_SOURCE: camera
      EXPERT_WEIGHTS: weights/near.pt
      EXPERT_CONF: "0.5"
      EXPERT_THREADS: "1"
      EXPERT_NICE: "10"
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
      FUSION_MODE: dual
      FUSION_GATE: paper
      FUSION_SMOOTHING: ma5
      FUSION_DEADLINE_S: "0.08"       # real time: about one frame period at 10 Hz, s
      FUSION_FRAME_WIDTH: "448"       # = CAMERA_SIZE, px (the gate's image centre)
      FUSION_FRAME_HEIGHT: "448"
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "fusion", "--timeout", "5"]

  mavlink_bridge:
    <<: *service
    command: ["python", "-m", "services.mavlink_bridge"]
    devices:
      - /dev/ttyUSB0:/dev/ttyUSB0     # the autopilot's TELEM port
    environment:
      <<: *session-env
      ZENOH_USER: mavlink_bridge
      ZENOH_PASSWORD: demo-mavlink_bridge-change-me
      MAVLINK_ENDPOINT: /dev/ttyUSB0,921600   # or udpin:0.0.0.0:14540 (PX4 SITL), udpin:0.0.0.0:14551 (ArduPilot SITL --out); docs/vehicle.md
      MAVLINK_AUTOPILOT: px4          # px4 | ardupilot: their LANDING_TARGET receivers read the angles differently
      MAVLINK_SYSTEM_ID: "1"          # the vehicle's system id
      MAVLINK_COMPONENT_ID: "191"     # MAV_COMP_ID_ONBOARD_COMPUTER
      MAVLINK_OFFBOARD: ""            # "1": stream the controller's velocity commands (the autopilot then flies our loop)
      MAVLINK_ALLOW_ARM: ""           # "1" (with offboard): switch to OFFBOARD/GUIDED and arm. Never by default
      MAVLINK_HFOV_DEG: "90"          # deg, for targets without intrinsics
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "mavlink_bridge", "--timeout", "5"]

  controller:
    <<: *service
    command: ["python", "-m", "services.controller"]
    environment:
      <<: *session-env
      ZENOH_USER: controller
      ZENOH_PASSWORD: demo-controller-change-me
      CONTROLLER_STATE_SOURCE: mavlink   # the autopilot's attitude and height, through the bridge
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "common.health", "controller", "--timeout", "5"]
