"""The MJX environment: observations, features, kernels, rewards, randomization, sampler."""
