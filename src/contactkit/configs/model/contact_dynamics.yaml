# Contact-feature dynamics (thesis ch. III, sizes of A.1). Fields: ContactDynamicsConfig.
family: contact_dynamics
variant: full            # full | no_offset | vision_only
n_points: 512
n_wrench_hist: 4
latent: 128
wrench_embed: 64
action_embed: 64
pointnet_widths: [64, 128, 256]
horizon: 3
alpha: 100.0
beta: 0.1
gamma: 0.1
rho: 0.1
loss_space: normalized   # MSEs on dataset-normalised values (si: metres, N)
