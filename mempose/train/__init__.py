"""mempose-train: training loop, schedule, checkpoints, exact resume, DDP."""
