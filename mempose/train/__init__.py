"""mempose-train: training loop, schedule, checkpoints, exact resume, DDP; the training ``Dataset``
(:mod:`mempose.train.dataset`)."""
