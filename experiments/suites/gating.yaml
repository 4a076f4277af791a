# Gates beyond the paper's (issue 13), measured on the benchmark's own trials:
#   python -m experiments.benchmark --suite experiments/suites/gating.yaml --out runs/gating [--resume]
# The same seed and scenario settings as standard.yaml, so each scenario's trials (city, start, wind draw) are
# the standard table's; every gate flies the same trials (paired), the prior gate with a 5 m prior error.
# Scenarios: nominal and the twin pad, and every standard scenario where dual lands below 100 % or above 0.3 m mean
# error in the published table (docs/results/benchmark: night 0/10, occlusion 1/10, style_hospital 0/10, style_tlof
# 2/10, glare 4/10, rain 7/10, twin 5/10, wind12 9/10, wind8 10/10 but 1.21 m; the other ten land 10/10 within 0.3 m).
trials: 10
seed: 0
models: [dual, "dual:confidence", "dual:tracked", "dual:uncertainty", "dual:learned", "dual:prior", "dual:oracle"]
defaults:
  time_limit_s: 150
  pad_prior_sigma_m: 5    # the mission's survey and GNSS error, m per axis (only the prior gate reads it)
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
