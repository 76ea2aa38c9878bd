"""ropotter_core.perception"""
