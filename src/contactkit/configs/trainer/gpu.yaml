# One GPU, mixed precision.
name: gpu
accelerator: gpu
devices: 1
precision: 16-mixed
max_epochs: 100
log_every_n_steps: 50
enable_progress_bar: true
