"""stablemimic-jax: StableMimic (tracking + fall recovery in one G1 policy) on JAX/MJX."""

__version__ = "0.1.0"
