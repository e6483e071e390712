"""Shipped study configs (JSON), read by :func:`torchrl_core.pipeline.study.load_study_config`."""
