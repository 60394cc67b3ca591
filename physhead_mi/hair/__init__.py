"""physhead_mi.hair"""
