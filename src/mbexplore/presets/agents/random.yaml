# Agent preset: random (task presets carry the thesis's hyperparameters).
agent: random
