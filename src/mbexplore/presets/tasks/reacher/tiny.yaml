# A smoke-test preset for CI and laptops: short trials, a small ensemble and
# planner, a few hundred steps (a run takes seconds on 2 cores). It checks
# that everything runs, not that anything is learned.
train:
  num_steps: 200
  trial_length: 50
  freq_train_model: 50
  freq_model_checkpoint: 100
dynamics:
  ensemble_size: 3
  num_elites: 3
  hidden_size: 32
  num_hidden_layers: 2
model_training:
  lr: 1.0e-3
  batch_size: 32
  num_epochs: 3
  patience: 3
planner:
  horizon: 5
  population_size: 20
  elite_ratio: 0.2
  num_iterations: 2
  num_particles: 3
exploration:
  num_uncertainty_trajectories: 1
