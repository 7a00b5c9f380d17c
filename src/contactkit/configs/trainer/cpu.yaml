# One CPU process.
name: cpu
accelerator: cpu
devices: 1
max_epochs: 20
log_every_n_steps: 10
deterministic: false
enable_progress_bar: true
