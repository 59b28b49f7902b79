"""Training: the config and loop (`trainer`), its recipes, checkpoints, ImageNet initialisation, and the
entry point `run.run_training` that the command-line tools call."""
