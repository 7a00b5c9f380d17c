# The point-cloud encoder-decoder baseline of thesis 4.5.1 (contactkit.models.ndcf_baseline):
#   contactkit train fit model=ndcf_baseline data=DIR
# Every field of NdcfBaselineConfig can be overridden (model.n_surface_out=…).
family: ndcf_baseline
