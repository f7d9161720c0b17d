"""Matched evaluation in plain MuJoCo: protocol, metrics, policies, worker pool, runner."""
