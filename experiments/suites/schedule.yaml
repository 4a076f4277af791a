# Compute-aware expert scheduling on the benchmark (issue 14 §2): the paper's dual with fusion's gated schedule,
#   python -m experiments.benchmark --suite experiments/suites/schedule.yaml --out runs/schedule [--resume]
# on the gating suite's scenarios and trials (gating.yaml: the same seed, cities, starts, winds and time limit),
# so that every row pairs with the gating run's `dual` row, flown with the paper's schedule (both experts on
# every frame): success and error against both's intervals, and each landing's expert CPU seconds
# (`expert_cpu_s` in the rows).
trials: 10
seed: 0
models: [dual]
defaults:
  time_limit_s: 150
  pad_prior_sigma_m: 5    # as gating.yaml, so that the trials' draws are the same (dual does not read it)
  schedule: gated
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
