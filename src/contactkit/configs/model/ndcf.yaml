# Neural Deforming Contact Fields (thesis ch. IV; sizes and weights of 4.4.1-4.4.2).
# Trained in stages on an `ndcf` dataset (docs/ndcf.md):
#   contactkit train fit model=ndcf stage=pretrain data=DIR     # O on the nominal SDF samples
#   contactkit train fit model=ndcf stage=train data=DIR        # O frozen; E, H_D, H_T, codes
#   contactkit train fit model=ndcf stage=contact data=DIR      # optional: H_T on inferred codes (docs/ndcf.md)
# Every field of contactkit.models.ndcf.NdcfConfig can be overridden (model.latent_dim=…).
family: ndcf
stage: ${stage}          # pretrain | train | contact (the top-level `stage=`)
pretrained: null         # stage=train: checkpoint of the pretrain run (default runs/ndcf/<exp>_pretrain/checkpoint.pt)
n_query: 4000            # off-surface query points per trial per step
n_surface: 2000          # surface points per trial per step
contact_positive_share: 0.0  # ours: share of the surface points drawn from the contact ones (0: uniform)
n_nominal: 2000          # nominal samples (pretrain) / nominal surface points (Chamfer target) per trial per step
code_lr: null            # learning rate of the trial codes (default optim.lr)
normalize_wrench: false  # standardise E's wrench input with stats.json (torques are ~100x smaller than forces)
trained: null            # stage=contact: the stage=train checkpoint (default runs/ndcf/<exp>_train/checkpoint.pt)
contact_codes: 1         # stage=contact: codes inferred per train trial (Eq. 4.6), each from another resample
contact_partial: 1024    # stage=contact: partial points a code is inferred from (evaluation's n_partial)
contact_band: 0.0        # stage=contact: r (m) > 0 adds query points within r of the surface, in contact within r
contact_lr: null         # stage=contact: learning rate of T's hypernetwork (default optim.lr)
latent_dim: 16           # L: trial code phi and wrench code psi
wrench_hidden: 16        # E: one hidden layer
object_hidden: [256, 256]
deform_hidden: [256]
contact_hidden: [256, 256]
hyper_hidden: [64]
hyper_per_tensor: false  # ours: one hypernetwork per weight / bias tensor of D and T (the authors' code)
center: [0.0, 0.0, 0.023]
scale: 0.03
xi: 0.01                 # normal loss
alpha: 1.0e-3            # embedding
beta: 1.0                # deformation
omega: 0.01              # Chamfer
gamma: 0.1               # contact BCE
zeta: 1.0e-6             # hypernetwork outputs
code_init_std: 0.1
eta: 1.0e-3              # inference latent regulariser (Eq. 4.6; 0.1 on real data)
infer_lr: 2.0e-3
infer_steps: 100
contact_threshold: 0.2   # epsilon of Eq. 4.2
contact_inputs: point    # point (thesis): T(q); ours: geometry, wrench_line, wrench_line_indent (docs/ndcf.md)
contact_reads_code: true  # false (ours): T reads the wrench code psi alone
contact_code_dropout: 0.0 # ours: probability that T reads phi = 0 for a trial of a training batch
contact_detach: false    # true (ours): the contact BCE does not train the codes phi
contact_cloud: false     # true (ours): T's hypernetwork also reads a PointNet code of the partial cloud
n_cloud: 1024            # contact_cloud: partial points per trial per step (evaluation's n_partial)
