# The size rule's suite (schedule_size.yaml) with schedule_ambiguous_both: a frame on which an expert reported
# more than one box (a second pad or a decoy in view) puts the next one on both experts, so that the paper's gate
# weighs a box of each rather than one expert's best unchallenged (the size rule's twin-pad loss, session 29),
#   python -m experiments.benchmark --suite experiments/suites/schedule_size_ambiguous.yaml --out runs/schedule_size_ambiguous [--resume]
# flown beside schedule_both.yaml on one host and paired with it:
#   python -m experiments.before_after --before runs/schedule_both --after runs/schedule_size_ambiguous
# The same scenarios, seed and settings as schedule_size.yaml; only schedule_ambiguous_both differs (a test checks it).
trials: 10
seed: 0
models: [dual]
defaults:
  time_limit_s: 150
  pad_prior_sigma_m: 5    # as schedule.yaml, so that the trials' draws are the same (dual does not read it)
  schedule: gated
  schedule_rule: size
  schedule_ambiguous_both: true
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
