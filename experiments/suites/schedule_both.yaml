# The schedule suite's trials with the paper's schedule (both experts on every frame), the baseline that
#   python -m experiments.benchmark --suite experiments/suites/schedule_both.yaml --out runs/schedule_both [--resume]
# flies beside schedule.yaml on one host, so that a change to the gated schedule is paired with `both` on the
# same CPU (the experts' numerics and CPU seconds depend on it: bf16 runs as f32 on a CPU without it):
#   python -m experiments.before_after --before runs/schedule_both --after runs/schedule
# The same scenarios, seed and settings as schedule.yaml; only the schedule differs (a test checks it).
trials: 10
seed: 0
models: [dual]
defaults:
  time_limit_s: 150
  pad_prior_sigma_m: 5    # as schedule.yaml, so that the trials' draws are the same (dual does not read it)
  schedule: both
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
