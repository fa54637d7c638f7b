"""Studies: compositions of training runs and diagnostics that reproduce the paper (RQ1, RQ2, ...)."""
