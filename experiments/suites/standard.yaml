# The robustness benchmark (issue 12): where each method breaks, and how badly.
#   python -m experiments.benchmark --suite experiments/suites/standard.yaml --out runs/benchmark [--resume]
# Every scenario draws each trial's city from 0..9999 (never trained on); a trial's start, city and wind
# draw are the same for every model (paired). Keys are experiments.trials options with _ for -.
trials: 10
seed: 0
models: [dual, "dual:tracked", "dual:confidence"]
defaults:
  time_limit_s: 150       # s of sim time; dual lands from 110 m in under 60 s
scenarios:
  nominal: {models: [dual, near, far, "dual:tracked", "dual:confidence"]}
  wind4: {wind: 4, gust: 1}
  wind8: {wind: 8, gust: 2, models: [dual, near, far, "dual:tracked", "dual:confidence"]}
  wind12: {wind: 12, gust: 3}
  haze: {weather: haze}
  dusk: {weather: dusk}
  night: {weather: night, models: [dual, near, far, "dual:tracked", "dual:confidence"]}
  rain: {weather: rain}
  glare: {weather: glare}
  noise: {weather: noise}
  drop20: {frame_drop: 0.2}
  drop50: {frame_drop: 0.5}
  twin: {twin_pad: true, models: [dual, near, far, "dual:tracked", "dual:confidence"]}
  occlusion: {occlusion: true}             # 10-30 % of the pad covered, drawn per trial
  style_hospital: {pad_style: hospital}    # pad styles no expert trained on
  style_tlof: {pad_style: tlof_number}
  high: {z0: "120,130,140,150", x0: "-100,-60", y0: "55,95"}
  realtime10: {clock: realtime, camera_hz: 10}
  latency150: {clock: realtime, camera_hz: 10, camera_latency_ms: 150}
