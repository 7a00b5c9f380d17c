# TacGraph (thesis 6.3.2-6.3.4): the estimator's settings, every field of
# contactkit.models.tacgraph.TacGraphConfig with its default (docs/tacgraph.md). Not trained: the serve
# family `tacgraph` exports it with the meshes' grid SDFs (docs/serving.md, "Estimators").
family: tacgraph
particles: 16
sigma_h1: 0.0005
sigma_h2: 0.0005
sigma_h3: 0.0005
sigma_h4: [0.1, 0.1, 0.1, 0.005, 0.005, 0.005]
contact_eps: 5.0
contact_factors: true
batched: true
iterations: 4
prior_sigma_rot: 1.0
prior_sigma_trans: 0.05
prior_sigma_contact: 0.05
prior_sigma_force: 50.0
grasp_axis: [0.0, 1.0, 0.0]
icp_iterations: 30
icp_model_points: 2000
