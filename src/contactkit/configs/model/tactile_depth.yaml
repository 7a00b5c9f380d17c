# The depth U-Net of thesis 6.3.1 (tactile image + reference of one sensor -> depth). Every field of
# contactkit.models.tactile.TactileDepthConfig, so each can be overridden. The thesis gives no sizes:
# ours are in docs/tactile.md, "Tactile models".
family: tactile_depth
image_size: [160, 120]     # [W, H] of the data's tactile images (sim tactile's image_size)
net_size: [80, 64]         # [W, H] the U-Net runs at (divisible by 2^(levels-1))
channels: [8, 16, 32, 64]  # per level: two 3x3 convolutions; 2x2 max-pool between levels
contact_weight: 4.0        # loss: L1 (mm) on all pixels + this x L1 on the label's contact pixels
free_frame_share: 0.25     # training: this share of a batch again as no-contact frames (reference, zero depth)
cloud_threshold_m: 5.0e-5  # predicted depth over this is a contact pixel of the tactile cloud P^T
