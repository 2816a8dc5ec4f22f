# 7-DOF reacher with the thesis's hyperparameters (SPEC table;
# reference/thesis_runs/reacher/{random,policy}_uncertainty/seed_0/config.yaml).
# The thesis's PETS baseline ran population 400, horizon 15 and patience 25;
# here every agent runs the exploration runs' settings (SPEC: matched configs).
train:
  # The thesis's num_steps (15,000) counted the steps after its random trial; ours counts all.
  num_steps: 15150
  trial_length: 150
  freq_train_model: 150
  freq_model_checkpoint: 600
model_training:
  lr: 4.0e-4
  weight_decay: 1.7e-4
  batch_size: 32
  num_epochs: 15
  patience: 15
  validation_ratio: 0.05
planner:
  horizon: 20
  population_size: 250
  elite_ratio: 0.1
  num_iterations: 5
  alpha: 0.1
  clipped_normal: false
  num_particles: 20
