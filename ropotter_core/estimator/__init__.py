"""ropotter_core.estimator"""
