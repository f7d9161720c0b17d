"""Physics backends (MJX `jax` / `warp`; C MuJoCo in the evaluator)."""
