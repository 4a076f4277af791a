# The gated schedule with fusion's rule by box size (schedule_rule: size, the candidate of session 29: the far
# expert alone while the chosen box's side is under 40 px, the near alone over 60 px, whichever expert drew it),
#   python -m experiments.benchmark --suite experiments/suites/schedule_size.yaml --out runs/schedule_size [--resume]
# flown beside schedule_both.yaml on one host and paired with it:
#   python -m experiments.before_after --before runs/schedule_both --after runs/schedule_size
# The same scenarios, seed and settings as schedule.yaml; only the rule differs (a test checks it).
trials: 10
seed: 0
models: [dual]
defaults:
  time_limit_s: 150
  pad_prior_sigma_m: 5    # as schedule.yaml, so that the trials' draws are the same (dual does not read it)
  schedule: gated
  schedule_rule: size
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
