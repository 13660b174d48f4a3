"""The run layer: what a training run of any agent shares (its config, the Trainer loop, checkpoints,
the asynchronous collection)."""
