# The schedule suite (schedule.yaml: the judged rule) with schedule_window: fusion names the chosen box's centre
# as the next frame's window, and the far expert reads only that part of the frame (its network at 416 px, not
# 832: 224 of the 448 px frame at the pad's whole-frame scale), the whole frame every 100th frame and after a
# frame without a box (unless that box was large),
#   python -m experiments.benchmark --suite experiments/suites/schedule_window.yaml --out runs/schedule_window [--resume]
# flown beside schedule_both.yaml on one host and paired with it:
#   python -m experiments.before_after --before runs/schedule_both --after runs/schedule_window
# The same scenarios, seed and settings as schedule.yaml; only schedule_window differs (a test checks it).
trials: 10
seed: 0
models: [dual]
defaults:
  time_limit_s: 150
  pad_prior_sigma_m: 5    # as schedule.yaml, so that the trials' draws are the same (dual does not read it)
  schedule: gated
  schedule_window: true
scenarios:
  nominal: {}
  twin: {twin_pad: true}
  style_hospital: {pad_style: hospital}
  style_tlof: {pad_style: tlof_number}
  occlusion: {occlusion: true}
  night: {weather: night}
  rain: {weather: rain}
  glare: {weather: glare}
  wind8: {wind: 8, gust: 2}
  wind12: {wind: 12, gust: 3}
