# The in-hand displacement CNN of thesis 6.3.1 (both sensors' images + references -> δ_t = [ω, v] in P).
# Every field of contactkit.models.tactile.TactileGraspConfig; sizes ours (docs/tactile.md, "Tactile models").
family: tactile_displacement
target: delta                # the label it predicts (tactile_wrench: wrench)
image_size: [160, 120]       # [W, H] of the data's tactile images
channels: [16, 32, 64, 64]   # stride-2 3x3 conv (+ a stride-1 one) per entry, then a global mean
hidden: [64]                 # head widths to the 6 outputs
