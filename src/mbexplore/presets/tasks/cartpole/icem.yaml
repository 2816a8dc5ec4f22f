# Cart-pole with iCEM (Pinneri et al. 2020) instead of the thesis's CEM: the
# thesis's model and training settings, a planner that evaluates
# 80 + 64 + 51 sequences (+ kept elites and the mean) per step instead of
# 5 x 350 = 1750: with the kept elites and the mean, 8.5x fewer model evaluations.
train:
  # The thesis's 3,000 steps after the random trial (ours counts the trial too).
  num_steps: 3200
  trial_length: 200
  freq_train_model: 50
  freq_model_checkpoint: 200
model_training:
  lr: 7.5e-4
  weight_decay: 3.0e-5
  batch_size: 256
  num_epochs: 25
  patience: 25
  validation_ratio: 0.0
planner:
  optimizer: icem
  horizon: 15
  population_size: 80
  elite_ratio: 0.125
  num_iterations: 3
  alpha: 0.1
  num_particles: 20
  noise_beta: 2.0
  population_decay: 1.25
  keep_elite_fraction: 0.3
  # The thesis's choice, executing the elites' mean; the paper's "best action" option is
  # return_mean_elites: false (not the setting the evidence in benchmarks/RESULTS.md ran).
  return_mean_elites: true
