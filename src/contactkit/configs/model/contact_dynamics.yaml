# Contact-feature dynamics (thesis ch. III; sizes of A.1). Every field of
# contactkit.models.contact_dynamics.ContactDynamicsConfig, so each can be overridden.
family: contact_dynamics
variant: full            # full | no_offset | vision_only
n_points: 512            # P, points per cloud (documentation; the PointNet takes any P)
resample_points: false   # encode n_points of larger clouds: a random subset per training batch, strided in eval
n_wrench_hist: 4         # H, F/T samples in the wrench input
prev_step: false         # the wrench MLP also reads the step before (prev_wrench, prev_action)
latent: 128              # z
wrench_embed: 64         # wrench part of z (the PointNet gives latent - wrench_embed)
action_embed: 64
pointnet_widths: [64, 128, 256]
pointnet_head: [128]
wrench_hidden: [64, 64]
dynamics_hidden: [256, 128]
offset_hidden: [128, 64]
contact_hidden: [64]
line_hidden: [128, 64]
wrench_head_hidden: [128, 64]
horizon: 3               # T
alpha: 100.0             # line weight (Eq. 3.2)
beta: 0.1                # wrench
gamma: 0.1               # latent consistency
rho: 0.1                 # action offset
line_order: min          # min over both endpoint orders | canonical
line_robust: 0.0         # >0: pseudo-Huber δ on each endpoint's distance (loss space units); 0: MSE
world_line_weight: 0.0   # line MSE after the model's own pose propagation (reaches the offset head)
loss_space: normalized   # MSEs on dataset-normalised values | si (metres, N)
latent_stop_grad: false
normalize_points: false  # standardise cloud xyz by the dataset's points stats
table_height: false      # 4th PointNet channel: height above the cloud's dominant plane
wrench_cop: false        # with table_height: the wrench MLP also reads where each wrench meets the table
offset_detach: false     # no gradient from the offset loss into z^q
dynamics_residual: false # z_{t+1} = z_t + f(z^q) instead of f(z^q) (A.1)
table_state: false       # carry the table plane in the state, moved by the kinematics of each step
tool_keypoints: 0        # with table_state: K lowest tool points carried; heads read their clearance
keypoints_from: lowest   # lowest (cloud points) | learned (an MLP on the PointNet embedding predicts them)
keypoint_hidden: [128]   # hidden widths of that MLP
keypoint_encoder: shared # what that MLP reads: shared | detached (no gradient into the PointNet) | own PointNet
head_heights: summary    # keypoint heights the heads read: summary (lowest, mean) | each (also every keypoint's)
clearance_weight: 0.0    # hinge: lowest keypoint below the table in contact, above it out of contact
clearance_margin: 0.001  # m
clearance_label_weight: 0.0  # out of contact, regress the lowest keypoint onto the scan clearance label
clearance_clip: 0.03     # m: clearances above this count as this there
