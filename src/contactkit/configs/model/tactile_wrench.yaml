# The grasp wrench CNN of thesis 6.3.1 (both sensors' images + references -> w_t = [f, τ] in P) and the
# contact flag b_t = ‖w_t‖_Σ > ε (Σ, ε chosen on val during the fit; docs/tactile.md, "Tactile models").
# Every field of contactkit.models.tactile.TactileGraspConfig; sizes ours.
family: tactile_wrench
target: wrench
image_size: [160, 120]
channels: [16, 32, 64, 64]
hidden: [64]
