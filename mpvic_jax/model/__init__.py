"""The model: the probabilistic ensemble (network layers, data and normaliser, the model, its
training over an optax transformation), the fused GPU kernels and a closed-form ideal impedance."""
