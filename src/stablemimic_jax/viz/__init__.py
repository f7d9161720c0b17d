"""Rendering: renderer, overlays, strips, videos, closed-loop push rollouts, reward plots."""
