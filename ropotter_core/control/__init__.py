"""ropotter_core.control"""
