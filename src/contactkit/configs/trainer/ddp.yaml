# Lightning's own DDP: several GPUs (or CPU processes with gloo: trainer.accelerator=cpu).
name: ddp
accelerator: auto
devices: 2
strategy: ddp
max_epochs: 100
log_every_n_steps: 50
enable_progress_bar: true
