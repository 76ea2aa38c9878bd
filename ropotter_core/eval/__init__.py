"""ropotter_core.eval"""
