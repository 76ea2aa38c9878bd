"""ropotter_core.teleop"""
