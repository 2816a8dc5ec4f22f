# Agent preset: explore-random (thesis Alg. 3.1; task presets carry the per-task settings).
agent: explore-random
exploration:
  uncertainty_map: log1p
  reward_map: identity
  num_uncertainty_trajectories: 3
  adaptive_uncertainty_freq: true
