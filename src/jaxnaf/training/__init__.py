"""One run or a sweep of runs as one compiled program: the trainer, the vmapped sweep, the
chunk loop (driver), checkpoints, memory planning, several processes."""
