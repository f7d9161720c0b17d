"""A training run on the host: the loop, its log, signals, checkpoints and the resume artifact."""
