"""ropotter_core.data"""
