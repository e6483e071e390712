"""Shipped study configs (TOML), read by :func:`torchrl_core.pipeline.study.load_study_config`."""
