# Agent preset: pets (task presets carry the thesis's hyperparameters).
agent: pets
