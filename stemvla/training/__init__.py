"""Reusable pieces of the training recipes: data, objectives, optimizers, checkpoints, evaluation."""
