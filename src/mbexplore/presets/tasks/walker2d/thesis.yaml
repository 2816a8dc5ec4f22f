# Walker2d with the thesis's hyperparameters (SPEC table;
# reference/thesis_runs/walker/{random,policy}_uncertainty/seed_0/config.yaml).
# The thesis's PETS baseline ran a population of 400 and checkpoints every
# 1,000 steps; here every agent runs the exploration runs' settings (SPEC:
# "ours must be" at matched configs).
train:
  # The thesis's num_steps (200,000) counted the steps after its random trial; ours counts all.
  num_steps: 201000
  trial_length: 1000
  freq_train_model: 1000
  freq_model_checkpoint: 10000
model_training:
  lr: 4.0e-4
  weight_decay: 1.7e-4
  batch_size: 32
  num_epochs: 15
  patience: 25
  validation_ratio: 0.05
planner:
  horizon: 15
  population_size: 250
  elite_ratio: 0.1
  num_iterations: 5
  alpha: 0.1
  clipped_normal: false
  num_particles: 20
