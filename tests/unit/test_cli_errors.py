"""Every command line rejects bad values before starting, with a message naming the option.

Each parser is called in-process with one bad value at a time (non-numbers,
out of range, NaN and inf, negative where positive is needed, unknown
choices, malformed endpoints and namespaces, min > max ranges) and must exit
with status 2 (argparse's) and an error line on stderr that names the
option. Bad defaults from the environment (EXPERT_CONF=abc, FUSION_WINDOW=0,
SIM_PHYSICS_HZ=nan, ...) are rejected the same way, naming the option and,
where the parser knows it, the variable. Parsing happens before anything
heavy: no Zenoh session is opened here (``zenoh.open`` fails the test), and
two subprocesses check that torch is not imported on the way to the error.
"""
from __future__ import annotations

import importlib

import pytest
import zenoh

from tests.conftest import ROOT

# The modules of every command line; the experts share services.expert.node.
MODULES = {
    "sim": "services.sim.__main__", "fusion": "services.fusion.__main__",
    "controller": "services.controller.__main__", "router": "common.router", "launch": "common.launch",
    "health": "common.health", "trials": "experiments.trials", "land": "experiments.land",
    "replay": "experiments.replay", "make_dataset": "experiments.make_dataset",
    "train_expert": "experiments.train_expert", "eval_detector": "experiments.eval_detector",
    "bench_sim": "bench.sim", "bench_detector": "bench.detector", "bench_latency": "bench.latency",
    "live_iou": "experiments.live_iou", "bench_transport": "bench.transport",
    "camera": "services.camera.__main__", "mavlink_bridge": "services.mavlink_bridge.__main__",
    "render_descent": "experiments.render_descent",
    "recorder": "services.recorder.__main__", "viewer": "services.viewer.__main__",
    "replay_mcap": "experiments.replay_mcap", "export": "experiments.export", "chaos": "experiments.chaos",
}
# Options every case of a command line needs besides the bad one.
REQUIRED = {
    "health": ["sim"], "land": ["--start", "0,0,50"], "replay": ["--start", "0,0,50"],
    "make_dataset": ["--regime", "far", "--n", "1", "--out", "out"],
    "train_expert": ["--expert", "far", "--data", "data", "--out", "out.pt"],
    "eval_detector": ["--expert", "far", "--weights", "weights/far.pt", "--out", "out"],
    "report": ["runs/none"],
    "live_iou": ["--expert", "far", "--weights", "weights/far.pt"],
    "camera": ["--source", "video.mp4"], "mavlink_bridge": ["--mavlink", "udpout:127.0.0.1:14540"],
    "recorder": ["--out", "out.mcap"], "replay_mcap": [str(ROOT / "README.md")],
    "render_descent": ["--out", "descent.avi"], "export": ["--expert", "far"],
    "chaos": ["--trials", "1", "--seed", "0"],
}


def parser(name: str):
    """``argv -> Namespace`` of a command line (imported only when its case runs: two load torch)."""
    if name in ("far_expert", "near_expert"):
        from services.expert.node import parse_args
        return lambda argv: parse_args(name.split("_")[0], argv)
    if name == "main":  # experiments.main passes its arguments on to experiments.trials
        from experiments.main import main
        return main
    if name == "report":  # experiments.report parses in main(), before it reads anything
        from experiments.report import main
        return main
    return importlib.import_module(MODULES[name]).parse_args


@pytest.fixture(autouse=True)
def no_session(monkeypatch):
    def refuse(*a, **kw):
        raise AssertionError("a Zenoh session was opened while parsing the command line")
    monkeypatch.setattr(zenoh, "open", refuse)


def rejects(capsys, name: str, argv: list[str], *phrases: str) -> str:
    """Parse; expect exit 2 and an error line naming every phrase. Returns that line."""
    with pytest.raises(SystemExit) as e:
        parser(name)(REQUIRED.get(name, []) + argv)
    err = capsys.readouterr().err
    assert e.value.code == 2, f"exit {e.value.code}, stderr:\n{err}"
    line = [ln for ln in err.splitlines() if "error:" in ln]
    assert line, f"no error line:\n{err}"
    for p in phrases:
        assert p in line[-1], f"{p!r} not named in: {line[-1]}"
    return line[-1]


def case(name, argv, *phrases, xfail=None):
    marks = [pytest.mark.xfail(strict=True, reason=xfail)] if xfail else []
    return pytest.param(name, argv, phrases or (argv[0],), id=f"{name}:{' '.join(argv)}", marks=marks)


BAD_OPTIONS = [
    # services
    case("sim", ["--physics-hz", "abc"]), case("sim", ["--physics-hz", "nan"]), case("sim", ["--physics-hz", "100"]),
    case("sim", ["--cmd-timeout-s", "-1"]), case("sim", ["--encoding", "png"]), case("sim", ["--width", "1.5"]),
    case("sim", ["--height", "0"]), case("sim", ["--fov-deg", "inf"]),
    case("sim", ["--connect", "http://x"]), case("sim", ["--connect", "tcp/127.0.0.1:7447,bogus"]),
    case("sim", ["--listen", "udp"]), case("sim", ["--namespace", "a//b"]), case("sim", ["--namespace", "a/*"]),
    case("sim", ["--mode", "router"]), case("sim", ["--log-level", "LOUD"]),
    case("sim", ["--tls-root-ca", "/nonexistent/ca.pem"]),
    case("far_expert", ["--conf", "abc"]), case("far_expert", ["--conf", "nan"]), case("far_expert", ["--conf", "1.5"]),
    case("far_expert", ["--nms-iou", "-0.1"]), case("far_expert", ["--threads", "0"]),
    case("far_expert", ["--threads", "two"]), case("near_expert", ["--conf", "inf"]),
    case("near_expert", ["--connect", "tcp/"]), case("far_expert", ["--policy", "fifo"]),
    case("fusion", ["--window", "0"]), case("fusion", ["--window", "2.5"]), case("fusion", ["--deadline-s", "nan"]),
    case("fusion", ["--deadline-s", "-1"]), case("fusion", ["--gate", "best"]), case("fusion", ["--fusion-mode", "both"]),
    case("fusion", ["--smoothing", "ema"]), case("fusion", ["--frame-width", "0"]),
    case("fusion", ["--frame-height", "abc"]),
    case("controller", ["--kp-lat", "nan"]), case("controller", ["--kp-lat", "-1"]),
    case("controller", ["--a-ref-px2", "abc"]), case("controller", ["--a-ref-px2", "0"]),
    case("controller", ["--max-retries", "1.5"]), case("controller", ["--max-retries", "-1"]),
    case("controller", ["--final-descent-mps", "9"]),  # above --max-descent-mps: a cross-field check
    case("controller", ["--t-lost-s", "0"]), case("controller", ["--max-lateral-mps", "inf"]),
    case("far_expert", ["--frame-source", "usb"]), case("controller", ["--state-source", "gps"]),
    case("far_expert", ["--backend", "tensorrt"]), case("near_expert", ["--backend", ""]),
    case("far_expert", ["--precision", "fp16"]),
    case("near_expert", ["--backend", "onnxruntime", "--precision", "bf16"], "--precision", "only --backend openvino"),
    case("camera", ["--rate", "-1"]), case("camera", ["--rate", "nan"]), case("camera", ["--size", "448"]),
    case("camera", ["--size", "0x10"]), case("camera", ["--hfov-deg", "180"]), case("camera", ["--encoding", "png"]),
    case("camera", ["--connect", "x"]),
    case("mavlink_bridge", ["--mavlink", "udp:14550"]), case("mavlink_bridge", ["--mavlink", "/dev/ttyUSB0"]),
    case("mavlink_bridge", ["--autopilot", "inav"]), case("mavlink_bridge", ["--system-id", "0"]),
    case("mavlink_bridge", ["--component-id", "256"]), case("mavlink_bridge", ["--offboard-hz", "5"]),
    case("mavlink_bridge", ["--hfov-deg", "nan"]), case("mavlink_bridge", ["--link-timeout-s", "0"]),
    case("mavlink_bridge", ["--allow-arm"]),
    # common
    case("router", ["--listen", "bogus"]), case("router", ["--log-level", "x"]),
    case("launch", ["--port", "abc"]), case("launch", ["--env", "novalue"]), case("launch", ["--namespace", "/x"]),
    case("launch", ["--log-level", "x"]),
    case("launch", ["--port", "-1"]), case("launch", ["--port", "70000"]),
    case("launch", ["--only", ","]),
    case("health", ["--timeout", "abc"]), case("health", ["--timeout", "nan"]), case("health", ["--timeout", "-1"]),
    case("health", ["--timeout", "0"]), case("health", ["--connect", "x"]),
    # experiments
    case("trials", ["--trials", "0"]), case("trials", ["--trials", "many"]), case("trials", ["--x0", "5,1"]),
    case("trials", ["--y0", "1"]), case("trials", ["--z0", "a,b"]), case("trials", ["--z0", "-1"]),
    case("trials", ["--z0", "80,nan"]), case("trials", ["--wind", "nan"]), case("trials", ["--gust", "-1"]),
    case("trials", ["--video", "99"]), case("trials", ["--models", "bogus"]), case("trials", ["--models", "a=dual:x"]),
    case("trials", ["--weather", "fog"]), case("trials", ["--time-limit-s", "0"]), case("trials", ["--seed", "x"]),
    case("trials", ["--seed", "-1"]), case("trials", ["--namespace", "/bad"]), case("trials", ["--scene-seed", "20000"]),
    case("trials", ["--helipad", "1,nan"]), case("trials", ["--parallel", "0"]),
    case("main", ["--trials", "abc"]), case("main", ["--wind", "nan"]),
    case("chaos", ["--z0", "40,x"]), case("chaos", ["--z0", "-5"]), case("chaos", ["--z0", "nan"]),
    case("chaos", ["--services", "sim"]),
    case("land", ["--start", "1,2"]), case("land", ["--start", "1,2,nan"]), case("land", ["--start", "1,2,-5"]),
    case("land", ["--yaw-deg", "nan"]), case("land", ["--wind", "-1"]), case("land", ["--scene-seed", "-1"]),
    case("land", ["--time-limit-s", "0"]), case("land", ["--model", "x"]), case("land", ["--helipad", "a,b"]),
    case("land", ["--weather", "fog"]), case("land", ["--gate", "x"]), case("land", ["--mavlink", "14550"]),
    case("land", ["--mavlink-autopilot", "inav"]),
    case("render_descent", ["--frames", "0"]), case("render_descent", ["--from-m", "-1"]),
    case("render_descent", ["--quality", "101"]), case("render_descent", ["--fps", "nan"]),
    case("replay", ["--start", "1,2"]), case("replay", ["--wind", "nan"]), case("replay", ["--wind", "-3"]),
    case("replay", ["--start", "0,0,-5"]), case("replay", ["--scene-seed", "-1"]), case("replay", ["--gate", "x"]),
    case("make_dataset", ["--n", "0"]), case("make_dataset", ["--n", "abc"]), case("make_dataset", ["--regime", "mid"]),
    case("make_dataset", ["--seed", "-2"]), case("make_dataset", ["--split", "x"]),
    case("train_expert", ["--lr", "nan"]), case("train_expert", ["--lr", "abc"]), case("train_expert", ["--lr", "0"]),
    case("train_expert", ["--momentum", "nan"]), case("train_expert", ["--momentum", "1"]),
    case("train_expert", ["--lrf", "-1"]), case("train_expert", ["--epochs", "0"]), case("train_expert", ["--crop", "33"]),
    case("train_expert", ["--val-n", "-1"]), case("train_expert", ["--warmup-iters", "-1"]),
    case("train_expert", ["--weight-decay", "inf"]), case("train_expert", ["--threads", "0"]),
    case("train_expert", ["--batch", "x"]), case("train_expert", ["--expert", "mid"]),
    case("eval_detector", ["--conf", "nan"]), case("eval_detector", ["--conf", "1"]),
    case("eval_detector", ["--n-per-band", "0"]), case("eval_detector", ["--expert", "x"]),
    case("eval_detector", ["--weights", "/nonexistent.pt"]), case("eval_detector", ["--test-seed", "-1"]),
    case("eval_detector", ["--occlusion", "0.1,0.9"]), case("make_dataset", ["--occlusion", "0.3"]),
    case("eval_detector", ["--exported", "/nonexistent.onnx"]), case("eval_detector", ["--precision", "bf16"]),
    case("eval_detector", ["--backend", "tensorrt"]),
    case("live_iou", ["--heights", "80,x"]), case("live_iou", ["--heights", "-5"]),
    case("live_iou", ["--cities", "0"]), case("live_iou", ["--first-seed", "300000"]),
    case("live_iou", ["--weights", "/nonexistent.pt"]), case("live_iou", ["--offset-m", "nan"]),
    case("export", ["--expert", "mid"]), case("export", ["--weights", "/nonexistent.pt"]),
    case("export", ["--out", "weights/far.pt"], "--out", "weights file itself"),
    case("report", ["--n-boot", "0"]), case("report", ["--n-boot", "x"]), case("report", ["--seed", "-1"]),
    # bench
    case("bench_sim", ["--frames", "0"]), case("bench_sim", ["--physics-s", "nan"]), case("bench_sim", ["--clock", "x"]),
    case("bench_sim", ["--weather", "fog"]), case("bench_sim", ["--seed", "-1"]), case("bench_sim", ["--repeats", "1.5"]),
    case("bench_detector", ["--frames", "0"]), case("bench_detector", ["--frames", "abc"]),
    case("bench_detector", ["--backends", "tensorrt"]), case("bench_detector", ["--backends", "onnxruntime"]),
    case("bench_detector", ["--backends", "torch,openvino-int8"], "--backends"),
    case("bench_latency", ["--start", "1,2"]), case("bench_latency", ["--time-limit-s", "nan"]),
    case("bench_latency", ["--time-limit-s", "-1"]), case("bench_latency", ["--scene-seed", "x"]),
    case("bench_latency", ["--paper-starts", "0"]), case("bench_latency", ["--expert-policy", "fifo"]),
    case("bench_latency", ["--pin-experts", "bogus"]), case("bench_latency", ["--camera-hz", "0"]),
    case("bench_latency", ["--schedule", "some"]),
    case("bench_latency", ["--schedule-rule", "box"]), case("bench_latency", ["--expert-backend", "onnxruntime:bf16"]),
    case("bench_latency", ["--expert-backend", "tensorrt"], "--expert-backend"), case("bench_latency", ["--floor-frames", "-1"]),
    case("bench_latency", ["--record", str(ROOT / "README.md")], "--record"),  # a file, not a directory
    case("bench_transport", ["--frames", "0"]), case("bench_transport", ["--hz", "nan"]),
    case("bench_transport", ["--link", "udp"]), case("bench_transport", ["--zenoh", "fast"]),
    # recording, replay, viewing (issue 15)
    case("recorder", ["--jpeg-quality", "0"]), case("recorder", ["--image", "png"]),
    case("recorder", ["--compression", "gzip"]), case("recorder", ["--chunk-kb", "1"]),
    case("recorder", ["--flush-s", "0"]), case("recorder", ["--flush-s", "nan"]), case("recorder", ["--queue", "0"]),
    case("recorder", ["--scene-seed", "-1"]), case("recorder", ["--helipad", "1,nan"]),
    case("recorder", ["--out", "."], "--out", "directory"), case("recorder", ["--namespace", "a//b"]),
    case("viewer", ["--port", "70000"]), case("viewer", ["--max-fps", "0"]), case("viewer", ["--history", "0"]),
    case("viewer", ["--jpeg-quality", "101"]), case("viewer", ["--speed", "0"]),
    case("viewer", ["--recording", "/nonexistent.mcap"]), case("viewer", ["--helipad", "x"]),
    case("replay_mcap", ["--model", "both"]), case("replay_mcap", ["--model", "dual:best"]),
    case("replay_mcap", ["--conf", "nan"]), case("replay_mcap", ["--window", "0"]),
    case("land", ["--record", "."], "--record", "directory"),
]


@pytest.mark.parametrize("name,argv,phrases", BAD_OPTIONS)
def test_a_bad_option_value_exits_2_naming_the_option(capsys, name, argv, phrases):
    rejects(capsys, name, argv, *phrases)


def test_a_missing_required_option_is_named(capsys):
    with pytest.raises(SystemExit) as e:
        parser("land")([])
    assert e.value.code == 2 and "--start" in capsys.readouterr().err


@pytest.mark.parametrize("service", ["a/b", "*", ""])
def test_health_names_a_bad_service(capsys, service):
    with pytest.raises(SystemExit) as e:
        parser("health")([service])
    assert e.value.code == 2 and "argument service" in capsys.readouterr().err


def env_case(name, env, *phrases, xfail=None):
    marks = [pytest.mark.xfail(strict=True, reason=xfail)] if xfail else []
    return pytest.param(name, env, phrases, id=f"{name}:{' '.join(f'{k}={v}' for k, v in env.items())}", marks=marks)


BAD_ENVIRONMENT = [
    env_case("far_expert", {"EXPERT_CONF": "abc"}, "--conf", "EXPERT_CONF"),
    env_case("near_expert", {"EXPERT_NMS_IOU": "nan"}, "--nms-iou", "EXPERT_NMS_IOU"),
    env_case("far_expert", {"EXPERT_THREADS": "0"}, "--threads", "EXPERT_THREADS"),
    env_case("near_expert", {"EXPERT_POLICY": "realtime"}, "--policy", "EXPERT_POLICY"),
    env_case("fusion", {"FUSION_WINDOW": "0"}, "--window", "FUSION_WINDOW"),
    env_case("fusion", {"FUSION_DEADLINE_S": "nan"}, "--deadline-s", "FUSION_DEADLINE_S"),
    env_case("fusion", {"FUSION_GATE": "best"}, "--gate", "FUSION_GATE"),
    env_case("fusion", {"FUSION_MODE": "both"}, "--fusion-mode", "FUSION_MODE"),
    env_case("sim", {"SIM_PHYSICS_HZ": "nan"}, "--physics-hz", "SIM_PHYSICS_HZ"),
    env_case("sim", {"SIM_ENCODING": "png"}, "--encoding", "SIM_ENCODING"),
    env_case("sim", {"SIM_WIDTH": "wide"}, "--width", "SIM_WIDTH"),
    env_case("sim", {"SIM_CMD_TIMEOUT_S": "0"}, "--cmd-timeout-s", "SIM_CMD_TIMEOUT_S"),
    env_case("controller", {"CONTROLLER_KP_LAT_MPS": "nan"}, "--kp-lat", "CONTROLLER_KP_LAT_MPS"),
    env_case("controller", {"CONTROLLER_MAX_RETRIES": "-1"}, "--max-retries", "CONTROLLER_MAX_RETRIES"),
    env_case("controller", {"CONTROLLER_FINAL_DESCENT_MPS": "9"}, "--final-descent-mps",
             "CONTROLLER_FINAL_DESCENT_MPS"),
    env_case("fusion", {"AAV_NAMESPACE": "/bad"}, "--namespace"),
    env_case("controller", {"ZENOH_TLS_ROOT_CA": "/nonexistent/ca.pem"}, "--tls-root-ca", "ZENOH_TLS_ROOT_CA"),
    env_case("sim", {"LOG_LEVEL": "LOUD"}, "--log-level"),
    env_case("far_expert", {"EXPERT_FRAME_SOURCE": "usb"}, "--frame-source", "EXPERT_FRAME_SOURCE"),
    env_case("near_expert", {"EXPERT_BACKEND": "cuda"}, "--backend", "EXPERT_BACKEND"),
    env_case("controller", {"CONTROLLER_STATE_SOURCE": "gps"}, "--state-source", "CONTROLLER_STATE_SOURCE"),
    env_case("camera", {"CAMERA_RATE_HZ": "fast"}, "--rate", "CAMERA_RATE_HZ"),
    env_case("camera", {"CAMERA_SIZE": "big"}, "--size", "CAMERA_SIZE"),
    env_case("mavlink_bridge", {"MAVLINK_OFFBOARD_HZ": "5"}, "--offboard-hz", "MAVLINK_OFFBOARD_HZ"),
    env_case("mavlink_bridge", {"MAVLINK_AUTOPILOT": "inav"}, "--autopilot", "MAVLINK_AUTOPILOT"),
    env_case("controller", {"ZENOH_MODE": "router"}, "--mode"),
    env_case("fusion", {"ZENOH_CONNECT": "bogus"}, "--connect"),
    env_case("launch", {"LOG_LEVEL": "LOUD"}, "--log-level"),
    env_case("recorder", {"RECORDER_FLUSH_S": "0"}, "--flush-s", "RECORDER_FLUSH_S"),
    env_case("recorder", {"RECORDER_IMAGE": "png"}, "--image", "RECORDER_IMAGE"),
    env_case("viewer", {"VIEWER_PORT": "abc"}, "--port", "VIEWER_PORT"),
    env_case("viewer", {"VIEWER_MAX_FPS": "-1"}, "--max-fps", "VIEWER_MAX_FPS"),
]


@pytest.mark.parametrize("name,env,phrases", BAD_ENVIRONMENT)
def test_a_bad_default_from_the_environment_exits_2_naming_it(capsys, monkeypatch, name, env, phrases):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    rejects(capsys, name, [], *phrases)


def test_good_values_still_parse(monkeypatch):
    monkeypatch.setenv("EXPERT_CONF", "0.4")
    monkeypatch.setenv("SIM_ENCODING", "jpeg")
    assert parser("far_expert")(["--threads", "2"]).conf == 0.4
    assert parser("sim")(["--width", "64"]).encoding == "jpeg"
    a = parser("land")(["--start", "-70,65,40", "--yaw-deg", "-90", "--time-limit-s", "60"])
    assert (a.start, a.yaw_deg, a.time_limit_s) == ([-70.0, 65.0, 40.0], -90.0, 60.0)
    assert parser("trials")(["--namespace", "t/1", "--seed", "3"]).namespace == "t/1"
    assert parser("health")(["fusion", "--timeout", "2.5"]).timeout == 2.5
    t = parser("train_expert")(REQUIRED["train_expert"] + ["--momentum", "0.9", "--lrf", "0", "--crop", "256"])
    assert (t.momentum, t.lrf, t.crop) == (0.9, 0.0, 256)


# -- nothing heavy before the error ---------------------------------------------------------

LIGHT = {name: MODULES[name] for name in ("sim", "fusion", "controller", "router", "launch", "health", "trials",
                                          "land", "replay", "make_dataset", "eval_detector", "bench_sim",
                                          "bench_latency", "live_iou", "bench_transport", "recorder", "viewer",
                                          "replay_mcap", "export", "bench_detector")}
