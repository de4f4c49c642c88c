"""Training loops that need more than their model: the prior's, with its model-error checks."""
