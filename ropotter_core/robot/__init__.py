"""ropotter_core.robot"""
