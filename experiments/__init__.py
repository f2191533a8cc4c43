"""Experiments: sweeps of seeds × methods × tasks × ablation axes, their aggregation and figures."""
