# Deformable tool on a rigid block (thesis ch. V, 5.3.1). Every field of
# contactkit.models.deformable_rigid.DeformableRigidConfig, so each can be overridden.
# The thesis gives no widths: chapter III's A.1 sizes (docs/deformable-rigid.md, "Model family").
family: deformable_rigid
env: cqp                 # cqp (table forces from the relaxed contact QP, at eval) | mlp (5.5.1.3 force head)
latent: 128              # l_t
tool_embed: 64           # tool-cloud PointNet embedding
vertex_embed: 64         # |V|x4 vertex-set PointNet embedding
action_embed: 64
pointnet_widths: [64, 128, 256]
pointnet_head: [128]
fuse_hidden: [128]       # E's fusing MLP: [tool, vertices, m, mu, g] -> latent
dynamics_hidden: [256, 128]
motion_hidden: [128, 64]
tool_hidden: [128, 64]
env_hidden: [128, 64]    # env=mlp only
max_vertices: 16         # = samples.max_vertices (env=mlp's candidates)
horizon: 4               # T (5.4.2); must equal the data's samples.horizon
alpha: 1.0               # tool contact point (Eq. 5.4)
beta: 1.0                # tool force (Eq. 5.4)
gamma: 0.1               # latent consistency (Eq. 5.5)
zeta: 1.0e-3             # latent scale (Eq. 5.5)
env_weight: 1.0          # env=mlp per-vertex force term (the thesis gives none)
loss_space: normalized   # normalized (by the dataset's stats) | si
latent_stop_grad: false
