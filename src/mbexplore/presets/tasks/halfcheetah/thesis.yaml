# HalfCheetah (PETS version) with the thesis's hyperparameters
# (SPEC table; reference/thesis_runs/cheetah/*/seed_0/config.yaml). The same
# settings for every agent, so PETS and exploration compare at matched configs.
train:
  # The thesis's num_steps (200,000) counted the steps after its random trial; ours counts all.
  num_steps: 201000
  trial_length: 1000
  freq_train_model: 1000
  freq_model_checkpoint: 10000
model_training:
  lr: 2.8e-4
  weight_decay: 1.0e-4
  batch_size: 32
  num_epochs: 12
  patience: 12
  validation_ratio: 0.0
planner:
  horizon: 15
  population_size: 200
  elite_ratio: 0.16
  num_iterations: 5
  alpha: 0.12
  clipped_normal: false
  num_particles: 20
