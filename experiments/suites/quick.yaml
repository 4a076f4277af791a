# A small suite for the tests: 3 trials, 4 scenarios, low starts near the pad (roofs reach 27 m: a start over
# the highest roof is 3-7 m above it, over the first trial's pad roof, 13.5 m high, 17-21 m).
trials: 3
seed: 0
models: [dual]
defaults:
  z0: "30,34"
  x0: "-84,-76"
  y0: "71,79"
  time_limit_s: 60
scenarios:
  nominal: {}
  wind8: {wind: 8, gust: 2}
  drop20: {frame_drop: 0.2}
  twin: {twin_pad: true}
