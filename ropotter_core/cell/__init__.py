"""ropotter_core.cell"""
