# Gates beyond the paper's (issue 13), measured on the benchmark's own trials:
#   python -m experiments.benchmark --suite experiments/suites/gating.yaml --out runs/gating [--resume]
# The same seed and scenario settings as standard.yaml, so each scenario's trials (city, start, wind draw) are
# the standard table's; every gate flies the same trials (paired), the prior gate with a 5 m prior error.
# Scenarios: nominal and the twin pad, and the families the issue names (unseen styles, night, rain, wind 8);
# the list follows the standard table: a scenario where dual lands every trial within 0.3 m leaves, one where it
# does not joins.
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
  night: {weather: night}
  rain: {weather: rain}
  wind8: {wind: 8, gust: 2}
