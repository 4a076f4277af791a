# A small suite for the tests: 3 trials, 4 scenarios, low starts near the pad (roofs reach 27 m).
trials: 3
seed: 0
models: [dual]
defaults:
  z0: "36,40"
  x0: "-84,-76"
  y0: "71,79"
  time_limit_s: 60
scenarios:
  nominal: {}
  wind8: {wind: 8, gust: 2}
  drop20: {frame_drop: 0.2}
  twin: {twin_pad: true}
