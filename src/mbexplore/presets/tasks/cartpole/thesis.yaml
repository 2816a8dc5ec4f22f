# Continuous cart-pole with the thesis's hyperparameters
# (SPEC table; reference/thesis_runs/cartpole/*/seed_0/config.yaml).
train:
  # The thesis's num_steps (3,000) counted the steps after its random trial; ours counts all.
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
  horizon: 15
  population_size: 350
  elite_ratio: 0.1
  num_iterations: 5
  alpha: 0.1
  clipped_normal: false
  num_particles: 20
