"""Shared fixtures. Environments are built and jitted once per module (compile once per shape)."""

import mpvic_jax  # noqa: F401  (sets the XLA CPU flags before JAX starts)

import os

import hypothesis

hypothesis.settings.register_profile("ci", max_examples=30, deadline=None, derandomize=True)
hypothesis.settings.register_profile("dev", max_examples=15, deadline=None)
hypothesis.settings.load_profile("ci" if os.environ.get("CI") else "dev")
