"""ropotter_core.policy"""
