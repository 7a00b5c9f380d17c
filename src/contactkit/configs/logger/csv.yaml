# CSV only (no W&B run directory).
wandb: false
