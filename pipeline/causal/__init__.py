"""Learning the causal Bayesian network of a task (paper section III-B): discretization,
Grow-Shrink structure learning and parameter estimation from one joint count table,
k-fold cross-validation, and the model artifact with its load API (`pipeline.causal.model`)."""
