"""The controllers: the paper's FS-MPC (the expert) and the MLP (model.json and its float64
reference controller). Both take the 8 measurements of README "Conventions" and return a vector index."""
