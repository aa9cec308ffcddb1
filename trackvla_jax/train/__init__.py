"""Training utilities: checkpoints of the training state, parameter exports and metric logs."""
