# The twin pad with the power to tell (issue 13 §3): the gating suite's twin scenario with 30 trials instead of 10,
#   python -m experiments.benchmark --suite experiments/suites/twin30.yaml --out runs/twin30 [--resume]
# for the paper's gate and the prior gate only. With 10 paired trials a gate whose whole advantage is landing the
# trials the paper's gate loses can be significant only if it wins 6 or more of them; the paper's gate loses about
# 3 in 10 here. The same seed and settings as gating.yaml; the starts are drawn for 30 trials at once
# (trials.draw_starts), so they are not the gating run's 10 plus 20: a fresh sample, every gate on the same 30.
trials: 30
seed: 0
models: [dual, "dual:prior"]
defaults:
  time_limit_s: 150
  pad_prior_sigma_m: 5    # the mission's survey and GNSS error, m per axis (only the prior gate reads it)
scenarios:
  twin: {twin_pad: true}
