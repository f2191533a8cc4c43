"""Fixtures for tests and benchmarks, outside the package the services run from: a fake
OpenAI-compatible VLM server (``stub_server``) and a tiny random Qwen3-VL built from a config
(``tiny_model``)."""
