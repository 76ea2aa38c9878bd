"""ropotter_core.geometry"""
