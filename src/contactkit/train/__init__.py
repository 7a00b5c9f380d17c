"""Training: LightningModules, DataModules, fit/eval entry points, the model
family registry, checkpoint format, metrics and plots. The only place that
imports Lightning."""
