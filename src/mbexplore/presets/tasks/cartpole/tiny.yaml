# A reduced-cost cart-pole preset for tests and laptops: a smaller ensemble
# and planner (60 x 5 x 15 x 3 = 13,500 model evaluations per step, 39x fewer than
# `thesis`'s 525,000, each through a network of about 1/13 of the FLOPs),
# which still learns to balance within a few hundred steps.
train:
  num_steps: 600
  trial_length: 200
  freq_train_model: 50
  freq_model_checkpoint: 200
dynamics:
  hidden_size: 64
  num_hidden_layers: 3
model_training:
  lr: 1.0e-3
  weight_decay: 3.0e-5
  batch_size: 64
  num_epochs: 25
  patience: 25
planner:
  horizon: 15
  population_size: 60
  elite_ratio: 0.1
  num_iterations: 3
  alpha: 0.1
  num_particles: 5
